"""The paper's Fig. 3 (ACT vs MXT+ scratch vs MXT+ pretrained) and Fig. 4 (MXT vs MXT+ on Scoop) from result rows.

Each figure is a 2 x 2 grid: success rate and task score (rows) in the id and ood variants (columns), one group of
bars per target, one bar per method; success bars carry their 95% Wilson interval, score bars their t interval. Rows
with a ``label`` (the pooled means over targets) are drawn as a group of that name.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import Patch

from lerobot_egox.envs.registration import VARIANTS

METHOD_LABELS = {
    "act": "ACT",
    "mxt_plus_scratch": "MXT+ (no pretraining)",
    "mxt_plus_pretrained": "MXT+ (pretrained)",
    "mxt_pretrained": "MXT (pretrained, no dreaming)",
}
# One colour per method in every figure (matplotlib's default cycle), so MXT+ pretrained looks alike in Fig. 3 and 4.
METHOD_COLORS = {"act": "C0", "mxt_plus_scratch": "C1", "mxt_plus_pretrained": "C2", "mxt_pretrained": "C3"}
METRICS = (("success_rate", "ci95", "success rate"), ("score", "score_ci95", "task score"))
BAR_GROUP_WIDTH = 0.8
POOLED_LABEL = "pooled"  # the group of the means over the targets every method was evaluated on


def _group(row: dict) -> str:
    return row.get("label") or f"{row['embodiment']}:{row['task']}"


def plot_methods(rows: Sequence[dict], methods: Sequence[str], path: Path, title: str) -> bool:
    """Draw ``methods`` over the targets they were evaluated on into ``path``; ``False`` if nothing to draw.

    A method is labelled by ``METHOD_LABELS``, any other name (an ``egox-report`` run) by itself."""
    rows = [row for row in rows if row["method"] in methods]
    if not rows:
        return False
    targets = list(dict.fromkeys(_group(row) for row in rows))
    cells = {(_group(r), r["variant"], r["method"]): r for r in rows}
    width = BAR_GROUP_WIDTH / len(methods)
    spare = itertools.cycle([f"C{i}" for i in range(10) if f"C{i}" not in METHOD_COLORS.values()])
    colors = {method: METHOD_COLORS.get(method) or next(spare) for method in methods}  # other runs: unused colours
    figure, axes = plt.subplots(2, 2, figsize=(max(6.0, 1.6 * len(targets) + 3), 6.5), squeeze=False, sharey="row")
    for row_index, (metric, interval, label) in enumerate(METRICS):
        for column, variant in enumerate(VARIANTS):
            ax = axes[row_index][column]
            for m, method in enumerate(methods):
                xs, heights, errors = [], [], [[], []]
                for t, target in enumerate(targets):
                    cell = cells.get((target, variant, method))
                    if cell is None:
                        continue
                    value, bounds = cell[metric], cell[interval] or (cell[metric], cell[metric])
                    xs.append(t - BAR_GROUP_WIDTH / 2 + (m + 0.5) * width)
                    heights.append(value)
                    errors[0].append(max(0.0, value - bounds[0]))
                    errors[1].append(max(0.0, bounds[1] - value))
                if xs:
                    legend = METHOD_LABELS.get(method, method)
                    ax.bar(xs, heights, width, yerr=errors, capsize=2, color=colors[method], label=legend)
            ax.set_xticks(range(len(targets)), targets, rotation=30, ha="right")
            ax.set_ylim(0, 1.05)
            ax.set_title(f"{label}, {variant}")
            ax.grid(axis="y", alpha=0.3)
    # One legend for the figure's methods that have a cell, in their own colours (an empty bar set has none).
    drawn = [method for method in methods if any(row["method"] == method for row in rows)]
    handles = [Patch(color=colors[method], label=METHOD_LABELS.get(method, method)) for method in drawn]
    axes[0][0].legend(handles=handles, fontsize="small", loc="upper left")
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return True

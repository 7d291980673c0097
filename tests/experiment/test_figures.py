"""Fig. 3 / Fig. 4 drawing: panel titles, one colour per method across figures, pooled groups."""

from __future__ import annotations

from matplotlib.colors import to_rgba

from lerobot_egox.experiment import figures
from lerobot_egox.experiment.results import summarize


def drawn_figure(monkeypatch, rows, methods, path):
    """The figure plot_methods draws (kept open instead of closed)."""
    kept = []
    monkeypatch.setattr(figures.plt, "close", kept.append)
    assert figures.plot_methods(rows, methods, path, "title")
    return kept[0]


def cell(target, variant, method, successes):
    embodiment, task = target.split(":")
    row = {"embodiment": embodiment, "task": task, "variant": variant, "method": method}
    return row | summarize(successes, [0.5] * len(successes))


def bar_colors(figure, legend: str) -> set:
    axis = figure.axes[0]
    (container,) = [c for c in axis.containers if getattr(c, "get_label", lambda: None)() == legend]
    return {patch.get_facecolor() for patch in container.patches}


def test_panels_are_metric_by_variant_and_a_method_keeps_its_colour(monkeypatch, tmp_path):
    rows = [cell("z1:scoop", v, m, [True, False]) for v in ("id", "ood") for m in figures.METHOD_COLORS]
    fig3 = drawn_figure(monkeypatch, rows, ("act", "mxt_plus_scratch", "mxt_plus_pretrained"), tmp_path / "3.png")
    fig4 = drawn_figure(monkeypatch, rows, ("mxt_pretrained", "mxt_plus_pretrained"), tmp_path / "4.png")
    titles = [axis.get_title() for axis in fig3.axes]
    assert titles == ["success rate, id", "success rate, ood", "task score, id", "task score, ood"]
    pretrained = figures.METHOD_LABELS["mxt_plus_pretrained"]
    assert bar_colors(fig3, pretrained) == bar_colors(fig4, pretrained) == {to_rgba("C2")}


def test_a_labelled_row_is_drawn_as_its_own_group(monkeypatch, tmp_path):
    rows = [cell("z1:scoop", "id", "act", [True]), {**cell("z1:scoop", "id", "act", [False]), "label": "pooled"}]
    figure = drawn_figure(monkeypatch, rows, ("act",), tmp_path / "f.png")
    assert [tick.get_text() for tick in figure.axes[0].get_xticklabels()] == ["z1:scoop", "pooled"]


def test_the_legend_names_only_the_methods_drawn_each_in_its_colour(monkeypatch, tmp_path):
    rows = [cell("xarm7:scoop", v, "mxt_plus_scratch", [False, True]) for v in ("id", "ood")]
    methods = ("act", "mxt_plus_scratch", "mxt_plus_pretrained")
    legend = drawn_figure(monkeypatch, rows, methods, tmp_path / "3.png").axes[0].get_legend()
    labels = [text.get_text() for text in legend.get_texts()]
    assert labels == [figures.METHOD_LABELS["mxt_plus_scratch"]]
    assert [to_rgba(handle.get_facecolor()) for handle in legend.legend_handles] == [to_rgba("C1")]

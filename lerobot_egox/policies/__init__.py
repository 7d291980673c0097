"""EgoX policies: MXT+ and its no-dreaming ablation MXT, as LeRobot policy types.

Importing this package registers the config types ``mxt_plus`` and ``mxt`` (cheap: no torch model is built).
LeRobot finds ``MXTPlusPolicy`` / ``MXTPolicy`` and ``make_mxt_plus_pre_post_processors`` /
``make_mxt_pre_post_processors`` by its naming convention; they are also importable from here, lazily.
"""

from typing import Any

from lerobot_egox.policies.configuration_mxt_plus import MXTConfig, MXTPlusConfig

__all__ = ["MXTConfig", "MXTPlusConfig", "MXTPlusPolicy", "MXTPolicy"]


def __getattr__(name: str) -> Any:
    if name in ("MXTPlusPolicy", "MXTPolicy"):
        from lerobot_egox.policies import modeling_mxt_plus

        return getattr(modeling_mxt_plus, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

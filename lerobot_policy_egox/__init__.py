"""LeRobot plugin entry: LeRobot imports this distribution by name, which registers EgoX's policies and env."""

import lerobot_egox  # noqa: F401  (registers mxt_plus, mxt and the egox env)

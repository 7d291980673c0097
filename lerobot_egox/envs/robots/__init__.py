"""One module per simulated embodiment, each with a ``build()`` returning its
:class:`~lerobot_egox.envs.robot.RobotModel`, and the hands and grippers they share; the registry
(:mod:`lerobot_egox.envs.registration`) builds each once."""

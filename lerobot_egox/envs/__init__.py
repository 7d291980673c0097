"""EgoX MuJoCo simulation: embodiments, Sort and Scoop tasks, controllers, experts, the LeRobot env config."""

"""EgoX policies: MXT+ and its no-dreaming ablation MXT, as LeRobot policy types."""

"""GDN grasp detection. `model.geometry`, `model.gripper`, `model.nms` and `model.metrics` need
numpy only; the network, training and Detector modules need torch."""

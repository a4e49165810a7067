"""Learning from people: data directory, collection, training, evaluation; no rclpy."""

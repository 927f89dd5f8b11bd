"""What actors and the learner say to each other: key expressions, messages, Zenoh sessions."""

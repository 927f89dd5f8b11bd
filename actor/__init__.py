"""The actor role: standalone processes that run vector environments and stream rollouts or gradients to the learner."""

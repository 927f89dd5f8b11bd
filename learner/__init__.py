"""The learner role: the parameter server that applies Hogwild updates and publishes weights."""

"""Navigation environments: a gymnasium env per task and a batched numpy vector env."""

import gymnasium as gym

ENV_ID = "usfnav/Navigation-v0"


def register_envs() -> None:
    """Registers `usfnav/Navigation-v0`; gymnasium also calls this through the package entry point."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="common.env.navigation:NavigationEnv")


register_envs()

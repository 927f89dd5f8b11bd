"""Launch and multi-machine deployment: `usfnav launch`, Zenoh configs, recipes."""

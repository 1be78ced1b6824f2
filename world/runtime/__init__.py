"""The run's processes and their wire: keys, messages, sessions, the world process."""

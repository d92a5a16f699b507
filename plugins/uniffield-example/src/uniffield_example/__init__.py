"""Example UniFField plugin: a key-frame volume backend."""

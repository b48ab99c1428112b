"""Shipped machine files (TOML), loaded with ``master.config.load_config``."""

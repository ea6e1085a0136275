"""Hydra entry points: ``mta-train``, ``mta-eval``, ``mta-export``, ``mta-inspect``, ``mta-cache-text``."""

CONFIG_PATH = "pkg://mta_plugin.conf"
VERSION_BASE = "1.3"

"""Hydra configuration groups shipped with mta_plugin (importable as ``mta_plugin.conf``)."""

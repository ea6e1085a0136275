"""Hydra configuration groups shipped with mta_plugin (importable as ``mta_plugin.conf``).

Importing this package (Hydra does, through ``pkg://mta_plugin.conf``) registers the
OmegaConf resolvers that the packaged configs use.
"""

from mta_plugin.conf.resolvers import register_resolvers

register_resolvers()

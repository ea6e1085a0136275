"""Hydra configuration groups shipped with mta_plugin (importable as ``mta_plugin.conf``).

Importing this package (Hydra does, through ``pkg://mta_plugin.conf``) registers the OmegaConf resolvers that
the packaged configs use and the schemas every config file starts from (:mod:`mta_plugin.conf.schema`).
"""

from mta_plugin.conf.resolvers import register_resolvers
from mta_plugin.conf.schema import register_schemas

register_resolvers()
register_schemas()

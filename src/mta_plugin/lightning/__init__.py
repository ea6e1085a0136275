"""Lightning integration: a LightningModule mixin and the callback that attaches MTA in ``setup``."""

from mta_plugin.lightning.callback import MTACallback
from mta_plugin.lightning.mixin import MTAMixin

__all__ = ["MTACallback", "MTAMixin"]

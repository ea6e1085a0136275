"""mta_plugin: Multimodal Task Alignment (BLA + DCA) for BEV detection + captioning stacks."""

__version__ = "0.1.0.dev0"

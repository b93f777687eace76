"""retouch-rl: TorchRL-based tactile vision-language-action policies for dexterous hands."""

__version__ = "0.1.0"

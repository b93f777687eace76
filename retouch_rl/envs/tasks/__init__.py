"""One module per task; each registers its ``Task`` subclass with ``@register_task``."""

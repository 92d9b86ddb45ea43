"""The original data logger: one CSV row per item_log message."""

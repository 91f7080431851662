"""Cohort runs (placeholder until the batch engine lands; see issue #6)."""


def add_batch_parser(sub) -> None:
    """Register ``atlasseg batch``; the real engine replaces this module."""
    return None

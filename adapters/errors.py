"""The one error adaptation raises: a plan or mapping that cannot be carried out."""


class AdaptError(ValueError):
    """Bad freeze plan, goal or action mapping, or domain difference; the message is one line."""

"""Errors that carry a message meant for the user (shown through Blender's report system)."""


class FabricaError(Exception):
    """A problem the user can act on: bad input, unsupported data, parameters out of range.

    The message is complete and readable on its own; operators report it with ``self.report({'ERROR'}, str(e))``.
    """

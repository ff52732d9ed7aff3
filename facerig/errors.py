"""Exceptions whose message is meant for the user: the CLI prints them as one line, no traceback."""


class FacerigError(Exception):
    """An error a user can act on; its message names the file, field, plugin or value at fault."""


class ConfigError(FacerigError):
    """A config or asset file is invalid."""


class GLUnavailableError(FacerigError):
    """No headless OpenGL context could be created."""


class PluginError(FacerigError):
    """A plugin could not be found, loaded or used."""

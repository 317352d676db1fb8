"""One exception family for everything a user can get wrong.

Every message names what is wrong and how to fix it; the UI shows it as a notification and the command
line prints it on one line with exit code 2.
"""


class HybridvizError(Exception):
    """Base class: a problem with input that the user can fix."""


class SceneError(HybridvizError):
    """A scene file is malformed: the message names the file, the field and what was expected."""


class SnapshotError(HybridvizError):
    """A snapshot file is malformed or does not agree with its own recomputation."""


class SettingsError(HybridvizError):
    """A setting is invalid: an unknown axis name, a rank-deficient essential matrix, a bad number."""


class ConfigurationError(HybridvizError):
    """The mechanism cannot be put in the requested configuration (loop closure fails, singular)."""


class LessonError(HybridvizError):
    """A lesson file is malformed, or does not fit the scene it is shown on."""

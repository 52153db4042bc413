"""The package's exceptions, in one place: every error names the input and what is wrong with it.

All derive from :class:`ScimError`, so a caller can catch the package's own errors apart from bugs.
"""

from __future__ import annotations


class ScimError(Exception):
    """Base of every error scim_ros raises on bad input or a failed step."""


class SettingsError(ScimError, ValueError):
    """A setting (node parameter, CLI option, config value) is unknown or has the wrong type."""

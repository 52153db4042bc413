"""``scim``: the command line (``main``) and one thin module per verb: parse options (built from the settings
dataclasses where a step has them), call the library, print."""

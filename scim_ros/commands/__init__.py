"""Sub-commands of the ``scim`` command line, one module each (``def main(argv) -> int``)."""

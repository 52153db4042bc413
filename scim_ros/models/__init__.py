"""Checkpoints shipped inside the package: the default base model and its manifest.

Found through :mod:`importlib.resources`, so they work from a source checkout, a wheel or a colcon
install alike; :func:`scim_ros.perception.manifest.shipped_model_path` names the file.
"""

"""Shipped checkpoints, installed as the package ``transfusor_env._shipped``.

``transfusor_env/_shipped`` is a symbolic link to this folder, so that the wheel carries the
weights as package data and :func:`transfusor_env.generation.checkpoint.shipped_path` finds them through
``importlib.resources``, whatever the working directory.
"""

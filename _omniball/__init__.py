"""omniball: operator console for omnidirectional ball-drive robots.

The installed names are ``omniball.planner``, ``omniball.drivers``, ``omniball.server`` and
``omniball.web``; in the source tree they are the top-level folders ``planner/``, ``drivers/``,
``server/`` and ``web/`` (mapped by ``[tool.setuptools.package-dir]`` in ``pyproject.toml``), so
the wheel installs one top-level package and collides with no other distribution.
"""

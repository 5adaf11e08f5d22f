"""The browser viewer (viser): scenes, episodes, datasets, evaluations and replays in 3D, live rollouts and
teleoperation; ``dostwins view`` (registered by :mod:`dostwins.viewer.commands`)."""

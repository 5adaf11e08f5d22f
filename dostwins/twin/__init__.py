"""Building a twin from a cell: ``dostwins twin new`` writes a scene from a scan, a robot, imported objects and
calibrations; ``dostwins twin check`` verifies it (registered by :mod:`dostwins.twin.commands`)."""

"""Starting a swarm: ``swarm run`` and its bridged vehicles, ``swarm deploy``'s units, ``swarm keys``."""

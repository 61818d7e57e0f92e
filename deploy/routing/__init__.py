"""The hosts' routers (``swarm router``), their beats, and the route watch of ``swarm run``'s supervisor."""

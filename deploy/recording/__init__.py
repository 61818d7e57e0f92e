"""``swarm record``'s MCAP logs and what is read and drawn from them: series, ``swarm plot``, ``swarm scene-plot``."""

"""The operator's commands to a running swarm: ``swarm mission``, ``swarm stop``/``resume``, ``swarm status``."""

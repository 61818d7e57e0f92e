"""``swarm netlab``: hosts as network namespaces on one machine, their faults, the delayer and the observers."""

"""The swarm as a Foxglove scene: the scene itself, ``swarm view`` live over WebSocket, the shipped layout."""

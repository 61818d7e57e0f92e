"""Stand-ins for what a swarm drives, for tests and rehearsals: the ArduPilot Rover emulator
(``swarm rover-emulator``). Only the tests and the tools themselves import them."""

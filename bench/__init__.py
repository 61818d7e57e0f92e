"""The benchmarks: ``swarm bench`` (the simulators, a run's processes, the transport floor, the largest swarm that
holds a rate, message latency) and the bridge's stop and turn measurements. Nothing else imports them."""

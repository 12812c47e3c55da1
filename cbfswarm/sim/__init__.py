"""In-process swarm simulator, scenarios, metrics and plots."""

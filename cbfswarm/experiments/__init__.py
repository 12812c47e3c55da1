"""Experiments on whole swarms: the multi-process launcher, the decentralized-vs-centralized
comparison, the randomized deadlock suite, and the reporting they share."""

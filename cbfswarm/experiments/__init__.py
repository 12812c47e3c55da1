"""Experiments on whole swarms: the multi-process launcher, the decentralized-vs-centralized
comparison, the randomized suite, recording, reports and the browser view, and the
reporting they share."""

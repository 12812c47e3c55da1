"""Experiments on whole swarms: launching, comparing, suites, recording, reports and
the browser view."""

"""Launcher, recorder, bag tools, replay, echo, latency and report of the needle-steering graph."""

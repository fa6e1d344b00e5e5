"""``gesturestream bench``: its scenarios (latency and capacity, offline and in-process
streams, replicas, floods, churn, the fuzzer, soaks, instruction counts) and the helpers
that measure a server process from outside."""

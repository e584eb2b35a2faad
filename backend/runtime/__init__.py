"""Runtime: the step kernel, the shared-memory telemetry rings and the real-time loop process."""

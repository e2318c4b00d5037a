"""The operator's side: the ``adpdock`` command, scenarios, and the in-process runner."""

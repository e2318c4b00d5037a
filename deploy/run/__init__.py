"""Running the flight software: the launcher and its supervisor, the ground view, the router, network
namespaces, process faults and systemd units."""

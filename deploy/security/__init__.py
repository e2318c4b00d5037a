"""Who may say what on the bus: the roles and access control built from the services' specs, and credentials."""

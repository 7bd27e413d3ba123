"""The service's routers: ``ops`` (health, readiness, version) and ``plan`` (``POST /plan``)."""

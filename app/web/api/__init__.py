"""The REST API and the live channel, one router module per resource."""

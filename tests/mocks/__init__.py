"""In-memory fakes of the world's ports (core.ports), for tests of the loop without a simulator."""

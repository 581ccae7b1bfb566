"""The service tests run the real server: ``posegraphd serve`` as a subprocess on 127.0.0.1."""

from posegraphd.launcher import Server, free_port, running_server

__all__ = ["Server", "free_port", "running_server"]

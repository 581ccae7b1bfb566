"""The ``posegraphd`` command line: it sits above ``backend``, ``api`` and ``frontends`` and wires them."""

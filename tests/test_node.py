from __future__ import annotations

import socket

from workers.node import node_identity


def test_outside_ray_a_node_is_its_host() -> None:
    assert node_identity() == socket.gethostname()

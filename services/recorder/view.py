"""The live view's addresses: rerun's gRPC server and its web viewer, both on loopback only.

Pure: nothing here imports rerun, so `auro up` can print the URL before the recorder starts.
"""

from __future__ import annotations

import socket
from urllib.parse import quote

LOOPBACK = "127.0.0.1"
SERVER_MEMORY_LIMIT = "512MiB"  # what the gRPC server buffers for late viewers (static data is always kept)


def grpc_uri(grpc_port: int) -> str:
    """The recording stream served by the recorder, as rerun's viewers connect to it."""
    return f"rerun+http://{LOOPBACK}:{grpc_port}/proxy"


def viewer_url(web_port: int, grpc_port: int) -> str:
    """The page to open: the web viewer, told to connect to the recorder's gRPC server."""
    return f"http://{LOOPBACK}:{web_port}/?url={quote(grpc_uri(grpc_port), safe='')}"


def web_viewer_args(web_port: int, grpc_port: int) -> list[str]:
    """Arguments of the rerun CLI that serves only the web viewer's files on loopback (the SDK's own
    `serve_web_viewer` binds every interface); the page connects to the recorder's server itself."""
    return ["--serve-web", "--bind", LOOPBACK, "--web-viewer-port", str(web_port), grpc_uri(grpc_port)]


def free_port() -> int:
    """A TCP port free on loopback now (the OS's pick; the recorder binds it a moment later)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])

"""The live viewer page (``GET /`` or ``/viewer`` on the WebSocket port): one HTML page
and an ES module (server/viewer_page/) that connect back to this server over WebSocket
and draw the streamed skeleton with three.js, and a user's VRM avatar with three-vrm
(both shipped in the package, MIT: THREE-LICENSE.txt, THREE-VRM-LICENSE.txt;
VENDORED.md says how the bundle was built): nothing is fetched from anywhere else. Only
the files listed here are served."""

from __future__ import annotations

from http import HTTPStatus
from pathlib import Path

from websockets.asyncio.server import ServerConnection
from websockets.http11 import Response

PAGE_DIR = Path(__file__).parent / "viewer_page"
FILES = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/viewer": ("index.html", "text/html; charset=utf-8"),
    "/viewer/": ("index.html", "text/html; charset=utf-8"),
    "/viewer/viewer.js": ("viewer.js", "text/javascript; charset=utf-8"),
    "/viewer/pcm-worklet.js": ("pcm-worklet.js", "text/javascript; charset=utf-8"),
    "/viewer/three.module.min.js": ("three.module.min.js", "text/javascript; charset=utf-8"),
    "/viewer/THREE-LICENSE.txt": ("THREE-LICENSE.txt", "text/plain; charset=utf-8"),
    "/viewer/vrm.bundle.min.js": ("vrm.bundle.min.js", "text/javascript; charset=utf-8"),
    "/viewer/THREE-VRM-LICENSE.txt": ("THREE-VRM-LICENSE.txt", "text/plain; charset=utf-8"),
}
# The page may load only itself and talk only to this server (blob: images: the textures
# inside a VRM file the user opens, which three.js decodes through object URLs).
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; connect-src 'self' ws: wss:; img-src 'self' data: blob:; style-src 'self' 'unsafe-inline'"
)


def viewer_response(connection: ServerConnection, path: str) -> Response | None:
    """The file for ``path``, or None when it is not one of the viewer's."""
    entry = FILES.get(path)
    if entry is None:
        return None
    name, content_type = entry
    response = connection.respond(HTTPStatus.OK, (PAGE_DIR / name).read_text(encoding="utf-8"))
    del response.headers["Content-Type"]
    response.headers["Content-Type"] = content_type
    response.headers["Cache-Control"] = "no-cache"
    response.headers["Content-Security-Policy"] = CONTENT_SECURITY_POLICY
    response.headers["X-Content-Type-Options"] = "nosniff"
    return response

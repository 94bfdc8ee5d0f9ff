"""The FrodoBots EarthRover SDK's HTTP endpoints, served by the driving world (:class:`RoverWorld`).

What LeRobot 0.6.1's ``earthrover_mini_plus`` robot calls, with the SDK's JSON shapes:

==================  ======  ===========================================================================
endpoint            method  answer
==================  ======  ===========================================================================
``/data``           GET     telemetry: ``speed`` [m/s], ``orientation`` [deg, compass: 0 north, 90 east],
                            ``latitude`` / ``longitude`` [deg] from the pose (world x east, y south,
                            around ``GPS_ORIGIN``), ``gyros`` (z: yaw rate [deg/s], counter-clockwise),
                            ``accels`` (y: lateral [m/s^2], z: gravity), ``rpms`` (from the speed),
                            ``mags`` empty (zeros in the robot); battery 100, signal 5, gps_signal 100
``/v2/front``       GET     ``{"front_frame": base64 JPEG of BGR pixels, "timestamp"}``: the front camera
``/v2/rear``        GET     ``{"rear_frame": ...}``: the same camera turned round (the road behind)
``/control``        POST    ``{"command": {"linear": l, "angular": a, "lamp": 0|1}}``, l and a numbers
                            (clipped to [-1, 1]): ONE control step of the world
                            (:mod:`caril_policy.rover.kinematics` maps them to speed and steering)
``/caril/expert``   GET     the world expert's command now: ``{"linear_velocity", "angular_velocity"}``
                            (the ``caril_expert`` teleoperator's action)
``/caril/state``    GET     episode, road, steps, pose, lane offset, progress
==================  ======  ===========================================================================

A malformed ``/control`` body (not JSON, no ``command`` object, a missing, non-numeric or non-finite
``linear`` / ``angular``) gets ``400`` with ``{"error": ...}`` and changes nothing; unknown paths get
``404``, a wrong method ``405``; the server keeps serving.

Why the standard library's ``http.server.ThreadingHTTPServer`` and not FastAPI/uvicorn: six JSON
endpoints for one client on the loopback need no routing, validation or async framework, and the
standard library adds no dependency to the package (nor an event loop to start and stop in tests); a
thread per request with one lock around the world is all the concurrency a 10 Hz robot loop needs.
"""

from __future__ import annotations

import base64
import json
import logging
import math
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from numbers import Real
from typing import Any

from caril_policy.rover.rover_world import RoverWorld

MAX_BODY = 64 * 1024  # [bytes] of a /control body
logger = logging.getLogger(__name__)


class BadRequest(ValueError):
    """A request the server refuses; ``status`` is its 4xx code."""

    def __init__(self, message: str, status: HTTPStatus = HTTPStatus.BAD_REQUEST):
        super().__init__(message)
        self.status = status


def parse_command(body: bytes) -> tuple[float, float, int]:
    """``(linear, angular, lamp)`` of a ``/control`` body; :class:`BadRequest` naming what is wrong."""
    try:
        payload = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise BadRequest(f"the body is not JSON: {error}") from None
    command = payload.get("command") if isinstance(payload, dict) else None
    if not isinstance(command, dict):
        raise BadRequest('the body must be {"command": {"linear": l, "angular": a}}')
    values = []
    for name in ("linear", "angular"):
        value = command.get(name)
        if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
            raise BadRequest(f"command.{name} must be a finite number in [-1, 1], got {value!r}")
        values.append(float(value))
    lamp = command.get("lamp", 0)
    if lamp not in (0, 1):
        raise BadRequest(f"command.lamp must be 0 or 1, got {lamp!r}")
    return values[0], values[1], int(lamp)


class RoverRequestHandler(BaseHTTPRequestHandler):
    """Routes the SDK's requests to ``self.server.world``."""

    server: RoverServer

    def do_GET(self) -> None:
        world = self.server.world
        routes = {
            "/data": world.telemetry,
            "/v2/front": lambda: {"front_frame": _b64(world.front_jpeg()), "timestamp": time.time()},
            "/v2/rear": lambda: {"rear_frame": _b64(world.rear_jpeg()), "timestamp": time.time()},
            "/caril/expert": world.expert,
            "/caril/state": world.state,
        }
        path = self.path.split("?", 1)[0]
        if path in routes:
            self._reply(HTTPStatus.OK, routes[path]())
        elif path == "/control":
            self._reply(HTTPStatus.METHOD_NOT_ALLOWED, {"error": "/control takes POST"})
        else:
            self._reply(HTTPStatus.NOT_FOUND, {"error": f"no endpoint {path}"})

    def do_POST(self) -> None:
        if self.path.split("?", 1)[0] != "/control":
            self._reply(HTTPStatus.NOT_FOUND, {"error": f"no POST endpoint {self.path}"})
            return
        try:
            linear, angular, lamp = parse_command(self._body())
        except BadRequest as error:
            logger.warning("refused /control: %s", error)
            self._reply(error.status, {"error": str(error)})
            return
        self.server.world.control(linear, angular, lamp)
        self._reply(HTTPStatus.OK, {"message": "Command sent successfully"})

    def _body(self) -> bytes:
        length = self.headers.get("Content-Length")
        if length is None:
            raise BadRequest("a Content-Length header is required", HTTPStatus.LENGTH_REQUIRED)
        try:
            size = int(length)
        except ValueError:
            raise BadRequest(f"bad Content-Length {length!r}") from None
        if not 0 <= size <= MAX_BODY:
            raise BadRequest(f"the body must be at most {MAX_BODY} bytes", HTTPStatus.REQUEST_ENTITY_TOO_LARGE)
        return self.rfile.read(size)

    def _reply(self, status: HTTPStatus, payload: dict[str, Any]) -> None:
        data = json.dumps(payload).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def log_message(self, format: str, *args) -> None:  # the default writes every request to stderr
        logger.debug("%s " + format, self.address_string(), *args)


class RoverServer(ThreadingHTTPServer):
    """The SDK server of one :class:`RoverWorld` at ``(host, port)`` (bound when made; ``world`` may be set
    after that, before ``serve_forever()`` runs it)."""

    daemon_threads = True

    def __init__(self, world: RoverWorld | None, host: str = "127.0.0.1", port: int = 8000):
        self.world = world
        super().__init__((host, port), RoverRequestHandler)


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")

"""Deployment settings of the supervision app, apart from the algorithm's parameters."""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
from dataclasses import dataclass, field

__all__ = ["Settings"]

TOKEN_ENV = "CLEARFIELD_TOKEN"


@dataclass(frozen=True)
class Settings:
    """Where the app listens, who may use it, where it records.

    Attributes:
        host, port: the HTTP server (loopback unless told otherwise).
        viser_port: the 3D view's own server (0: no 3D view).
        token: the access token; from $CLEARFIELD_TOKEN, else generated at start-up.
        db_path: the SQLite records.
        allowed_hosts: Host headers accepted (DNS rebinding); the bind address, localhost
            and 127.0.0.1 by default.
        expiry_s: an undecided proposal expires after this long (simulated seconds).
        cooldown_s: after a veto, the next proposal waits this long.
        scene, injection, mode, seed, headless: the trial started with the server.
        source, right, arm, loop_video, calibration: what is supervised (see
            app.web.session.SourceSpec): the simulated cavity by default.
    """

    host: str = "127.0.0.1"
    port: int = 8000
    viser_port: int = 8080
    token: str = field(default_factory=lambda: os.environ.get(TOKEN_ENV)
                       or secrets.token_urlsafe(24), repr=False)
    db_path: str = "clearfield.db"
    allowed_hosts: tuple[str, ...] = ()
    expiry_s: float = 30.0
    cooldown_s: float = 2.0
    scene: str = "cavity"
    injection: str = "top-left"
    mode: str = "closed-loop"
    seed: int = 0
    headless: bool = False
    start_trial: bool = True
    source: str = "sim"
    right: str | None = None
    arm: str = "sim"
    loop_video: bool = False
    calibration: str | None = None

    def __post_init__(self) -> None:
        if len(self.token) < 16:
            raise ValueError(f"the access token must have at least 16 characters "
                             f"(${TOKEN_ENV} has {len(self.token)})")

    @property
    def spec(self):
        from app.web.session import SourceSpec

        return SourceSpec(self.source, self.right, self.arm, self.loop_video, self.calibration)

    @property
    def hosts(self) -> list[str]:
        return list(self.allowed_hosts or {self.host, "127.0.0.1", "localhost"})

    @property
    def session_value(self) -> str:
        """The session cookie's value: derived from the token, never the token itself."""
        return hmac.new(self.token.encode(), b"clearfield-session", hashlib.sha256).hexdigest()

    @property
    def dashboard_url(self) -> str:
        # The token rides in the fragment, which browsers never send to the server.
        return f"http://{self.host}:{self.port}/#token={self.token}"

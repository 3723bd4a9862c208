"""Who may use the labelling page and what it takes from a browser: the page's token (kept in
the store, so that tabs get back in after a restart), the same-origin check of its websocket,
a per-tab rate limit, and checks of values a tab sends.

The page is viser's client; it opens its websocket at the address in the page URL's
``websocket`` parameter, so the token travels in that address's path (``/token=...``), and
the server refuses a connection without it or from a page of another origin.
"""

from __future__ import annotations

import contextlib
import hmac
import ipaddress
import math
import os
import re
import secrets
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from pcal.errors import OptionError

#: Commands a tab may send at once, and how many a second it gets back.
BURST, PER_SECOND = 30, 15.0


#: The store's file that keeps its page's token, so that a restarted server lets the tabs
#: left open back in (readable by its owner only: it grants what the store's files do).
TOKEN_NAME = "page-token"
_TOKEN = re.compile(r"[A-Za-z0-9_-]{32,}")


def new_token() -> str:
    """A random token for the page's address (as Jupyter's)."""
    return secrets.token_urlsafe(24)


def store_token(root: Path) -> str:
    """The page token of the store at ``root``: the one kept in ``root/page-token``, or a new
    one, kept there (mode 0600)."""
    path = Path(root) / TOKEN_NAME
    with contextlib.suppress(OSError, UnicodeDecodeError):
        kept = path.read_text().strip()
        if _TOKEN.fullmatch(kept):
            return kept
    token = new_token()
    temp = path.with_name(f".{TOKEN_NAME}.{os.getpid()}.tmp")
    with os.fdopen(os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600), "w") as f:
        f.write(token + "\n")
    os.replace(temp, path)  # never readable by others, even for a moment
    return token


def page_url(host: str, port: int, token: str) -> str:
    """The address to open: viser's page with its websocket address carrying ``token``."""
    netloc = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    return f"http://{netloc}/?websocket=ws://{netloc}/token={token}"


def is_loopback(host: str) -> bool:
    """Whether ``host`` is this machine only (127.0.0.0/8, ::1 or localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def refusal(token: str, path: str, headers) -> str | None:
    """Why a websocket handshake (its request ``path`` and ``headers``) is refused, or None:
    it must carry the token, and a browser's ``Origin`` must be the page's own (the
    ``Host`` it asked)."""
    given = path.partition("token=")[2] if path.startswith("/token=") else ""
    if not hmac.compare_digest(given.encode(), token.encode()):
        return "no valid token (open the address that pcal annotate --serve printed)"
    origin = headers.get("Origin")
    if origin is not None and urlsplit(origin).netloc.lower() != \
            str(headers.get("Host", "")).lower():
        return f"a page of another origin ({origin[:80]})"
    return None


@dataclass
class RateLimit:
    """A token bucket: :data:`BURST` commands at once, then :data:`PER_SECOND`."""

    tokens: float = BURST
    last: float = field(default_factory=lambda: time.monotonic())

    def take(self) -> bool:
        """Whether one more command may run now."""
        now = time.monotonic()
        self.tokens = min(BURST, self.tokens + max(0.0, now - self.last) * PER_SECOND)
        self.last = now
        if self.tokens < 1:
            return False
        self.tokens -= 1
        return True


def vector(value, size: int, what: str) -> np.ndarray:
    """``value`` as ``size`` finite floats; raises :class:`OptionError` naming ``what``."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        array = None
    if array is None or array.shape != (size,) or not np.isfinite(array).all():
        raise OptionError(what, f"is not {size} finite numbers: {str(value)[:40]}")
    return array


def number_in(value, low: float, high: float, what: str) -> float:
    """``value`` as a float in [low, high]; raises :class:`OptionError` naming ``what``."""
    if isinstance(value, bool) or not isinstance(value, int | float) or \
            not math.isfinite(value) or not low <= value <= high:
        raise OptionError(what, f"must be {low:g} to {high:g}, got {str(value)[:40]}")
    return float(value)

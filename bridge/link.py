"""The bridge's MAVLink link: a pymavlink connection that never blocks the control loop and never raises on
what it receives, and the check of a connection string. No decisions: bridge/core.py makes them."""

from __future__ import annotations

import contextlib
import os
import re
import threading
import time
from collections import Counter
from typing import Any

from pymavlink import mavutil

from swarmshape.bridge import ardurover as ar

_RECONNECT_S = 1.0
_MAX_MSGS_PER_POLL = 2000


class BridgeError(RuntimeError):
    """The bridge cannot do its job (no vehicle, wrong vehicle, refused mode or arming)."""


_LOG_SUFFIXES = (".tlog", ".bin", ".log", ".mavlink", ".raw", ".csv")


def check_connection(text: str) -> tuple[str, int | None]:
    """Split ``DEVICE[,BAUD]`` and refuse what is not a live link; returns (device, baud or None)."""
    text = str(text).strip()
    if not text:
        raise ValueError("the MAVLink connection string is empty")
    baud: int | None = None
    m = re.fullmatch(r"(.+),(\d+)", text)
    if m and not text.startswith(("tcp:", "udp", "tcpin:")):
        text, baud = m.group(1), int(m.group(2))
    if text.lower().endswith(_LOG_SUFFIXES) or text.startswith(("csv:", "ws", "mcast:")):
        raise ValueError(f"{text!r} is not a live MAVLink link (use tcp:, udp:, udpin:, udpout: or a serial device)")
    m = re.fullmatch(r"(tcp|tcpin|udp|udpin|udpout|udpbcast):([^:]+):(\d+)", text)
    if text.startswith(("tcp", "udp")) and not m:
        raise ValueError(f"MAVLink connection {text!r} must look like tcp:HOST:PORT or udpin:HOST:PORT")
    if m and not 0 < int(m.group(3)) < 65536:
        raise ValueError(f"port in {text!r} is out of range")
    return text, baud


class MavlinkLink:
    """A pymavlink connection that never blocks the control loop and never raises on what it receives.

    (Re)connecting runs in a daemon thread: a TCP connect to a dead remote host can block for minutes.
    pymavlink's own TCP EOF handler prints and reconnects synchronously, so the link replaces it.
    """

    def __init__(self, connection: str, *, baud: int, source_system: int, source_component: int,
                 signing_key: bytes | None, accept_unsigned: bool):
        self.device, baud_in_string = check_connection(connection)
        self.baud = baud_in_string or baud
        self._source = (source_system, source_component)
        self._key = signing_key
        self._accept_unsigned = accept_unsigned
        self._timestamp = 0
        self._conn: Any = None
        self._connecting: threading.Thread | None = None
        self._result: Any = None
        self._retry_at = 0.0
        self._down = False
        self._closed = False
        self.counters: Counter[str] = Counter()
        self.last_error = ""

    # -- connection
    def _open(self) -> None:
        try:
            os.environ["MAVLINK20"] = "1"  # pymavlink picks its wire version from the environment
            conn = mavutil.mavlink_connection(
                self.device, baud=self.baud, source_system=self._source[0], source_component=self._source[1],
                dialect="ardupilotmega", autoreconnect=False, retries=0)
            if hasattr(conn, "handle_eof"):
                conn.handle_eof = self._mark_down
                conn.handle_disconnect = self._mark_down
            self._apply_signing(conn)
            self._result = conn
        except ImportError as exc:
            self._result = BridgeError(f"{self.device}: {exc} (serial links need pyserial)")
        except Exception as exc:  # whatever the OS or pymavlink raise: report it, retry later
            self._result = exc
        if self._closed and not isinstance(self._result, BaseException):
            self._result.close()

    def _apply_signing(self, conn: Any) -> None:
        if self._key is None:
            return
        self._timestamp = max(ar.signing_timestamp(time.time()), self._timestamp + 1)
        conn.setup_signing(self._key, sign_outgoing=True, initial_timestamp=self._timestamp, link_id=1,
                           allow_unsigned_callback=(lambda _mav, _msgid: True) if self._accept_unsigned else None)

    def set_accept_unsigned(self, accept: bool) -> None:
        """Whether unsigned or wrongly signed frames from the vehicle are taken (no key: all are)."""
        self._accept_unsigned = accept
        if self._conn is not None and self._key is not None:
            self._conn.mav.signing.allow_unsigned_callback = (lambda _m, _i: True) if accept else None

    def _mark_down(self) -> None:
        self._down = True

    def _lost(self, why: str) -> None:
        self.last_error = why
        self.counters["disconnects"] += 1
        if self._conn is not None:
            self._timestamp = max(self._timestamp, int(self._conn.mav.signing.timestamp))
            with contextlib.suppress(OSError):
                self._conn.close()
        self._conn, self._down, self._retry_at = None, False, time.monotonic() + _RECONNECT_S

    def _progress_connect(self, now: float) -> None:
        if self._connecting is None:
            if now >= self._retry_at and not self._closed:
                self._result = None
                self._connecting = threading.Thread(target=self._open, name="mavlink-connect", daemon=True)
                self._connecting.start()
            return
        if self._connecting.is_alive():
            return
        self._connecting, result = None, self._result
        if isinstance(result, BridgeError):
            raise result
        if isinstance(result, BaseException):
            self.last_error = f"{type(result).__name__}: {result}"
            self._retry_at = now + _RECONNECT_S
            return
        self._conn = result
        self.counters["connects"] += 1

    @property
    def connected(self) -> bool:
        return self._conn is not None

    def close(self) -> None:
        self._closed = True
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()
            self._conn = None

    # -- traffic
    def poll(self, now: float) -> list[Any]:
        """Every good message that arrived (possibly none); bad frames are counted, never raised."""
        if self._conn is None:
            self._progress_connect(now)
            return []
        out: list[Any] = []
        try:
            for _ in range(_MAX_MSGS_PER_POLL):
                msg = self._conn.recv_msg()
                if msg is None:
                    break
                if msg.get_type() == "BAD_DATA":
                    reason = str(getattr(msg, "reason", ""))
                    self.counters["rejected_signature" if "signature" in reason else "bad_frames"] += 1
                    continue
                self.counters["received"] += 1
                if msg.get_signed():
                    self.counters["signed"] += 1  # verified against our key (pymavlink marks no others)
                out.append(msg)
        except OSError as exc:
            self._lost(f"{type(exc).__name__}: {exc}")
        except Exception:  # garbage that gets past pymavlink's robust parser: count it, keep the link
            self.counters["parse_errors"] += 1
        if self._down:
            self._lost("the vehicle side closed the connection")
        return out

    def send(self, msg: Any) -> bool:
        if self._conn is None:
            return False
        try:
            self._conn.mav.send(msg)
        except OSError as exc:
            self._lost(f"{type(exc).__name__}: {exc}")
            return False
        if self._down:
            self._lost("the vehicle side closed the connection")
            return False
        self.counters["sent"] += 1
        return True

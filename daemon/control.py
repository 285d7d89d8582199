"""Control-API request parsing and parameter validation (transport-independent).

Requests are UTF-8 JSON objects ``{"id": ..., "cmd": "...", "args": {...}}``; responses are
``{"id": ..., "ok": true, "result": ...}`` or ``{"id": ..., "ok": false, "error": {"code",
"message"}}``.  Everything here is pure: it never touches the daemon's state, so a malformed
request cannot change anything.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

from scanner.errors import ParameterError, ScannerError

__all__ = ["COMMANDS", "DEFAULT_LEASE_S", "DEVICE_PARAMS", "LEASE_RANGE_S", "PARAMS", "ControlError",
           "Request", "error_response", "ok_response", "parse_request", "validate_params",
           "validate_scan_args", "validate_still_args"]

#: commands the daemon answers (docs/stream.md describes each)
COMMANDS = ("status", "scan", "stop", "get_calibration", "set_params", "get_params", "shutdown",
            "selftest", "ping", "keepalive", "device_status", "calibrate", "write_calibration")

#: continuous scanning asked for over the control API stops this long (s) after the last request
#: of the client that asked (``keepalive`` or any other request), unless ``scan`` names ``lease_s``
DEFAULT_LEASE_S = 10.0
#: the ``lease_s`` a ``scan`` may ask for (s)
LEASE_RANGE_S = (0.1, 3600.0)

#: settable parameters: name -> (type, low, high, unit)
PARAMS: dict[str, tuple[type, float, float, str]] = {
    "rate_hz": (float, 0.0, 120.0, "Hz"),
    "capture_timeout_s": (float, 0.05, 120.0, "s"),
    "publish_raw": (bool, 0, 1, ""),
    "backoff_max_s": (float, 0.01, 600.0, "s"),
    "preview_frame": (int, 0, 255, ""),
    "preview_every": (int, 0, 255, ""),
}

#: settable parameters of the unit itself: name -> unit.  Applied to the open device through
#: scanner.capabilities (ExposureControl, LaserControl), which checks the range and words the
#: error; not kept by the daemon (a reopened unit starts from its own settings)
DEVICE_PARAMS: dict[str, str] = {"exposure_us": "us", "laser_current_ma": "mA"}


class ControlError(ScannerError):
    """A request the daemon refuses (code: bad_request, unknown_command, too_large, busy ...)."""

    code = "bad_request"


@dataclass(frozen=True)
class Request:
    id: Any
    cmd: str
    args: dict[str, Any]


def _json_id(v: Any) -> Any:
    """``v`` if it is an id we can echo (a JSON scalar, finite), else None."""
    if v is None or isinstance(v, (str, int, bool)):
        return v
    if isinstance(v, float) and math.isfinite(v):
        return v
    return None


def _id_error(v: Any) -> ControlError | None:
    """Why ``v`` cannot be a request id (None if it can): structured or non-finite ids."""
    if isinstance(v, float) and not math.isfinite(v):
        return ControlError(f"request 'id' must be finite, not {v}")
    if not (v is None or isinstance(v, (str, int, float, bool))):
        return ControlError(f"request 'id' must be a JSON scalar (string, number, true, false or null), "
                            f"not {'an object' if isinstance(v, dict) else 'an array'}")
    return None


def parse_request(body: bytes, *, max_bytes: int) -> Request:
    """Parse and check one request body; raises :class:`ControlError` (with ``.request_id``)."""
    if len(body) > max_bytes:
        raise ControlError(f"request is {len(body)} bytes, the limit is {max_bytes}", code="too_large")
    try:
        doc = json.loads(body.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ControlError(f"request is not UTF-8 ({exc.reason} at byte {exc.start})") from exc
    except json.JSONDecodeError as exc:
        raise ControlError(f"request is not JSON ({exc.msg} at character {exc.pos})") from exc
    except RecursionError as exc:
        raise ControlError("request JSON is nested too deeply") from exc
    if not isinstance(doc, dict):
        raise ControlError(f"request must be a JSON object, not {type(doc).__name__}")
    rid = doc.get("id")
    cmd = doc.get("cmd")
    args = doc.get("args", {})
    err: ControlError | None = _id_error(rid)
    if err is not None:
        pass
    elif not isinstance(cmd, str):
        err = ControlError("request needs a string 'cmd'")
    elif cmd not in COMMANDS:
        err = ControlError(f"unknown command {cmd[:64]!r} (known: {', '.join(COMMANDS)})",
                           code="unknown_command")
    elif args is None:
        args = {}
    elif not isinstance(args, dict):
        err = ControlError(f"'args' must be a JSON object, not {type(args).__name__}")
    extra = sorted(set(doc) - {"id", "cmd", "args"})
    if err is None and extra:
        err = ControlError(f"unknown request key(s): {', '.join(k[:32] for k in extra[:5])}")
    if err is not None:
        err.request_id = _json_id(rid)  # type: ignore[attr-defined]
        raise err
    return Request(_json_id(rid), cmd, args)


def _check_keys(args: dict[str, Any], allowed: set[str], cmd: str) -> None:
    extra = sorted(set(args) - allowed)
    if extra:
        raise ParameterError(f"{cmd}: unknown argument(s) {', '.join(k[:32] for k in extra[:5])} "
                             f"(known: {', '.join(sorted(allowed)) or 'none'})")


def get_number(args: dict[str, Any], key: str, default: float, lo: float, hi: float, unit: str,
               *, integer: bool = False) -> float:
    v = args.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
        raise ParameterError(f"{key} must be {'an integer' if integer else 'a number'}, not {v!r}"[:200])
    if not math.isfinite(v) or not (lo <= v <= hi):
        raise ParameterError(f"{key} = {v}{unit} is outside [{lo:g}, {hi:g}]{unit}")
    return v


def validate_scan_args(args: dict[str, Any], default_rate: float) -> tuple[bool, int, float, float]:
    """(continuous, count, rate_hz, lease_s) from ``scan`` arguments (lease: s, continuous only);
    ``still`` / ``still_attempts`` are checked by :func:`validate_still_args`."""
    _check_keys(args, {"count", "continuous", "rate_hz", "lease_s", "still", "still_attempts"}, "scan")
    cont = args.get("continuous", False)
    if not isinstance(cont, bool):
        raise ParameterError(f"continuous must be true or false, not {cont!r}"[:200])
    count = int(get_number(args, "count", 1, 1, 10000, "", integer=True))
    rate = float(get_number(args, "rate_hz", default_rate, 0.0, 120.0, " Hz"))
    lease = float(get_number(args, "lease_s", DEFAULT_LEASE_S, *LEASE_RANGE_S, " s"))
    if cont and "count" in args:
        raise ParameterError("scan: give either continuous or count, not both")
    if not cont and "lease_s" in args:
        raise ParameterError("scan: lease_s applies to continuous scanning only")
    return cont, count, rate, lease


#: captures a still scan takes at most unless ``still_attempts`` says otherwise
DEFAULT_STILL_ATTEMPTS = 5


def validate_still_args(args: dict[str, Any]) -> int:
    """Most captures of a still scan (``scan {"still": true[, "still_attempts": N]}``, N in
    1..20, default 5), 0 for an ordinary scan; a still scan is one single scan."""
    still = args.get("still", False)
    if not isinstance(still, bool):
        raise ParameterError(f"still must be true or false, not {still!r}"[:200])
    if not still:
        if "still_attempts" in args:
            raise ParameterError("scan: still_attempts applies to still scans only (still: true)")
        return 0
    if args.get("continuous", False) or int(args.get("count", 1)) != 1:
        raise ParameterError("scan: a still scan is one single scan (no continuous, count 1)")
    return int(get_number(args, "still_attempts", DEFAULT_STILL_ATTEMPTS, 1, 20, "", integer=True))


def validate_params(args: dict[str, Any]) -> dict[str, Any]:
    """Check every ``set_params`` value against :data:`PARAMS` (and the type of each
    :data:`DEVICE_PARAMS` value: whole numbers; their range is the unit's to check); all or
    nothing.  Returns the checked values, device parameters included."""
    if not args:
        raise ParameterError(f"set_params needs at least one of {', '.join([*PARAMS, *DEVICE_PARAMS])}")
    _check_keys(args, set(PARAMS) | set(DEVICE_PARAMS), "set_params")
    out: dict[str, Any] = {}
    for k, v in args.items():
        if k in DEVICE_PARAMS:
            if isinstance(v, bool) or not isinstance(v, int):
                raise ParameterError(f"{k} must be a whole number of {DEVICE_PARAMS[k]}, not {v!r}"[:200])
            out[k] = v
            continue
        typ, lo, hi, unit = PARAMS[k]
        if typ is bool:
            if not isinstance(v, bool):
                raise ParameterError(f"{k} must be true or false, not {v!r}"[:200])
            out[k] = v
        elif typ is int:
            out[k] = int(get_number(args, k, 0, lo, hi, unit, integer=True))
        else:
            out[k] = float(get_number(args, k, 0, lo, hi, unit and f" {unit}"))
    return out


def ok_response(rid: Any, result: Any) -> bytes:
    return json.dumps({"id": rid, "ok": True, "result": result}, separators=(",", ":"),
                      default=str).encode("utf-8")


def error_response(rid: Any, code: str, message: str) -> bytes:
    return json.dumps({"id": rid, "ok": False, "error": {"code": code, "message": message[:1000]}},
                      separators=(",", ":")).encode("utf-8")

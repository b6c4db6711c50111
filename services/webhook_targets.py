"""Where a webhook may point, and how its deliveries are signed (issue 12).

:func:`check_url` is the one policy that ``POST /v1/webhooks`` applies at registration and the
workers' delivery task applies again before every attempt (``workers.webhooks``): no
credentials in the URL; no host that is, or resolves to, a loopback, private, link-local,
multicast, reserved or unspecified address (IPv4, IPv6, IPv4-mapped/6to4/Teredo/NAT64 IPv6, and
the loose IPv4 forms ``inet_aton`` reads, e.g. ``2852039166`` or ``0x7f.1``), unless the
``webhook_allow_hosts`` setting names the host or a network holding the address. The checked
address is returned, so the caller connects to it (pinning: no second resolution to rebind).

Signatures: ``X-Microgeo-Timestamp: <unix s>`` and ``X-Microgeo-Signature: t=<ts>,v1=<hex
HMAC-SHA256(secret, f"{ts}.{body}")>`` (Stripe's scheme); :func:`verify` is what a receiver does.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import re
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import urlsplit

from services.settings import Settings

IP = ipaddress.IPv4Address | ipaddress.IPv6Address


class RefusedTarget(ValueError):
    """The URL may not be called (the message says why, without naming what answered)."""


def _default_resolve(host: str, port: int) -> list[str]:
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    return list(dict.fromkeys(info[4][0] for info in infos))


#: Resolves a host name to its addresses; tests replace it (a name that turns private later).
resolver: Callable[[str, int], list[str]] = _default_resolve

_PART = re.compile(r"^(0x[0-9a-f]*|0[0-7]*|[1-9][0-9]*)$", re.IGNORECASE)


def parse_ipv4_loose(host: str) -> ipaddress.IPv4Address | None:
    """The IPv4 address ``inet_aton`` would read from ``host`` (``2852039166``, ``0x7f.1``,
    ``0177.0.0.1``, ``127.1``), or None when ``host`` is not such a form."""
    parts = host.rstrip(".").split(".") if host else []
    if not 1 <= len(parts) <= 4 or not all(_PART.match(p) for p in parts):
        return None
    try:
        nums = [int(p, 16) if p.lower().startswith("0x") else int(p, 8) if p.startswith("0") and p != "0"
                else int(p) for p in (x if x.lower() != "0x" else "0x0" for x in parts)]
    except ValueError:
        return None
    *head, last = nums
    if any(n > 255 for n in head) or last >= 256 ** (4 - len(head)):
        return None
    value = 0
    for n in head:
        value = value * 256 + n
    value = value * 256 ** (4 - len(head)) + last
    return ipaddress.IPv4Address(value)


def _literal(host: str) -> IP | None:
    try:
        return ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return parse_ipv4_loose(host)


def forbidden_reason(addr: IP) -> str | None:
    """Why ``addr`` may not be a webhook target (None: it may)."""
    if isinstance(addr, ipaddress.IPv6Address):
        mapped = addr.ipv4_mapped or addr.sixtofour or (addr.teredo[1] if addr.teredo else None)
        if mapped is not None:
            return forbidden_reason(mapped)
        if addr in ipaddress.ip_network("64:ff9b::/96"):  # NAT64: the embedded IPv4 address
            return forbidden_reason(ipaddress.IPv4Address(int(addr) & 0xFFFFFFFF))
    for attr, word in (("is_unspecified", "unspecified"), ("is_loopback", "loopback"),
                       ("is_link_local", "link-local"), ("is_multicast", "multicast"),
                       ("is_reserved", "reserved"), ("is_private", "private")):
        if getattr(addr, attr):
            return word
    if isinstance(addr, ipaddress.IPv4Address) and addr in ipaddress.ip_network("100.64.0.0/10"):
        return "private"  # carrier-grade NAT (shared address space)
    if not addr.is_global:
        return "reserved"
    return None


def _allowed(host: str, addr: IP | None, allow: list[str]) -> bool:
    for entry in allow:
        entry = entry.strip().lower()
        if not entry:
            continue
        try:
            net = ipaddress.ip_network(entry, strict=False)
        except ValueError:
            if host.lower().rstrip(".") == entry.rstrip("."):
                return True
            continue
        if addr is not None and addr.version == net.version and addr in net:
            return True
    return False


@dataclass(frozen=True)
class Target:
    """A checked URL: where to connect (``address``) and what to say (``host``)."""

    url: str
    scheme: str
    host: str
    port: int
    address: str | None  # None: the name does not resolve (now)

    def pinned_url(self) -> str:
        """The URL with its host replaced by the checked address."""
        parts = urlsplit(self.url)
        ip = ipaddress.ip_address(self.address)
        netloc = f"[{ip}]" if ip.version == 6 else str(ip)
        netloc += f":{self.port}"
        path = parts.path or "/"
        return f"{self.scheme}://{netloc}{path}" + (f"?{parts.query}" if parts.query else "")

    def host_header(self) -> str:
        default = 443 if self.scheme == "https" else 80
        h = f"[{self.host}]" if ":" in self.host else self.host
        return h if self.port == default else f"{h}:{self.port}"


def check_url(url: str, settings: Settings, *, require_resolution: bool) -> Target:
    """The checked target of ``url``; :class:`RefusedTarget` naming the reason otherwise.

    Every address the host resolves to must be allowed (a name with one private address among
    public ones is refused). With ``require_resolution`` false (registration), a name that does
    not resolve now is accepted: it is resolved and checked again at each delivery.
    """
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise RefusedTarget(f"not a valid URL ({exc})") from None
    scheme = parts.scheme.lower()
    if scheme not in ("http", "https"):
        raise RefusedTarget("must be an http:// or https:// address")
    if parts.username is not None or parts.password is not None or "@" in parts.netloc:
        raise RefusedTarget("must not carry credentials (user:password@)")
    host = (parts.hostname or "").rstrip(".")
    if not host:
        raise RefusedTarget("has no host")
    port = port or (443 if scheme == "https" else 80)
    allow = list(settings.webhook_allow_hosts)
    literal = _literal(host)
    if literal is not None:
        addresses = [str(literal)]
    else:
        try:
            addresses = resolver(host, port)
        except (OSError, UnicodeError, ValueError):  # no such name, a label too long, a NUL
            addresses = []
        if not addresses:
            if require_resolution:
                raise RefusedTarget(f"host {host} does not resolve")
            return Target(url, scheme, host, port, None)
    chosen = None
    for text in addresses:
        addr = ipaddress.ip_address(text.split("%", 1)[0])
        if _allowed(host, addr, allow):
            chosen = chosen or str(addr)
            continue
        reason = forbidden_reason(addr)
        if reason:
            shown = f"{host} resolves to a {reason} address" if literal is None else f"is a {reason} address"
            raise RefusedTarget(f"{shown}; only public addresses are called "
                                "(or those named by the webhook_allow_hosts setting)")
        chosen = chosen or str(addr)
    return Target(url, scheme, host, port, chosen)


# --- signing -------------------------------------------------------------------------------

def signature(secret: str, timestamp: int, body: bytes) -> str:
    """The hex HMAC-SHA256 of ``f"{timestamp}.{body}"`` with ``secret``."""
    return hmac.new(secret.encode(), f"{timestamp}.".encode() + body, hashlib.sha256).hexdigest()


def sign_headers(secret: str, body: bytes, timestamp: int | None = None) -> dict[str, str]:
    ts = int(time.time()) if timestamp is None else timestamp
    return {"X-Microgeo-Timestamp": str(ts), "X-Microgeo-Signature": f"t={ts},v1={signature(secret, ts, body)}"}


def verify(secret: str, header: str, body: bytes, *, tolerance_s: int = 300, now: float | None = None) -> bool:
    """What a receiver does: the ``v1`` signature matches and ``t`` is within the tolerance."""
    fields = dict(p.split("=", 1) for p in header.split(",") if "=" in p)
    try:
        ts = int(fields["t"])
    except (KeyError, ValueError):
        return False
    if abs((time.time() if now is None else now) - ts) > tolerance_s:
        return False
    return hmac.compare_digest(fields.get("v1", ""), signature(secret, ts, body))


def is_ip_literal(host: str) -> bool:
    """Whether ``host`` is an address rather than a name (no TLS server name for it)."""
    return _literal(host) is not None

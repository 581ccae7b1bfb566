"""The service's settings: one ``Settings`` object, environment prefix ``POSEGRAPHD_``.

Authentication: bearer tokens come from ``tokens`` and/or ``token_file``. Each entry is ``TOKEN`` (every
session) or ``TOKEN session1,session2`` (those sessions only; the list may be written in brackets,
``TOKEN [session1,session2]``). In the token file, ``#`` starts a comment and blank lines are ignored. In the
environment, ``POSEGRAPHD_TOKENS`` is a JSON list (``'["t1", "t2 s1,s2"]'``) or a single entry.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from backend.errors import InputError
from backend.storage import check_session_name

MiB = 1024 * 1024


@dataclass(frozen=True)
class TokenEntry:
    """One configured token; ``sessions`` is None when it grants every session."""

    digest: bytes  # sha256 of the token: compared instead of the token, so lengths never leak
    sessions: frozenset[str] | None
    label: str  # "token #<n>", what the access log names (never the token itself)


@dataclass(frozen=True)
class Principal:
    """Who a request is authorised as. ``sessions`` None means every session."""

    label: str
    sessions: frozenset[str] | None = None

    def allows(self, session: str) -> bool:
        return self.sessions is None or session in self.sessions


ANONYMOUS = Principal("anonymous")  # no tokens configured: every request is allowed

AuthOutcome = Literal["ok", "unauthenticated", "forbidden"]


class TokenTable:
    """The configured bearer tokens. Empty means authentication is off."""

    def __init__(self, entries: list[TokenEntry]) -> None:
        self.entries = entries

    def __bool__(self) -> bool:
        return bool(self.entries)

    def __len__(self) -> int:
        return len(self.entries)

    def check(self, presented: str | None, session: str | None) -> tuple[AuthOutcome, Principal | None]:
        """Authenticate ``presented`` (the bearer token, or None) for ``session`` (None: no session named).

        Every configured token is compared (constant time, on sha256 digests) whatever matches, so the time
        taken says nothing about which token, or how much of one, was right.
        """
        if not self.entries:
            return "ok", ANONYMOUS
        digest = hashlib.sha256((presented or "").encode("utf-8", "surrogatepass")).digest()
        matched: TokenEntry | None = None
        for entry in self.entries:
            if hmac.compare_digest(digest, entry.digest) and matched is None:
                matched = entry
        if presented is None or matched is None:
            return "unauthenticated", None
        principal = Principal(matched.label, matched.sessions)
        if session is not None and not principal.allows(session):
            return "forbidden", principal
        return "ok", principal


def parse_token_entry(text: str, where: str) -> tuple[str, frozenset[str] | None] | None:
    """``(token, sessions)`` of one ``TOKEN [session1,session2]`` entry; None for a blank/comment line."""
    text = text.split("#", 1)[0].strip()
    if not text:
        return None
    token, _, rest = text.partition(" ")
    rest = rest.strip()
    if rest.startswith("[") and rest.endswith("]"):
        rest = rest[1:-1]
    if not rest:
        return token, None
    names = [n.strip() for n in rest.replace(" ", ",").split(",") if n.strip()]
    for name in names:
        try:
            check_session_name(name)
        except InputError:
            raise InputError(f"{where}: {name!r} is not a session name (expected TOKEN [session1,session2])",
                             field="token_file" if "line" in where else "tokens") from None
    return token, frozenset(names)


def _is_loopback(host: str) -> bool:
    host = host.strip().strip("[]")
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Everything the service is configured with (environment variables ``POSEGRAPHD_<FIELD>``)."""

    model_config = SettingsConfigDict(env_prefix="POSEGRAPHD_", extra="ignore")

    host: str = Field(default="127.0.0.1", description="Address to bind; non-loopback needs a token.")
    port: int = Field(default=8000, ge=0, le=65535)
    data_dir: Path = Field(default=Path("var/posegraphd"), description="Where the session logs live.")
    tokens: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="Bearer tokens: 'TOKEN' or 'TOKEN session1,session2'.")
    token_file: Path | None = Field(default=None, description="File of token lines, '#' comments.")
    max_request_bytes: int = Field(default=32 * MiB, ge=1024, description="Largest request body, bytes.")
    max_batch_factors: int = Field(default=10_000, ge=1, description="Most factors in one POST.")
    max_sessions: int = Field(default=256, ge=1, description="Most sessions (one process each).")
    idle_refine_s: float = Field(default=0.5, ge=0, description="Refine after this idle time, s (0: off).")
    checkpoint_every: int = Field(default=2000, ge=1, description="Checkpoint every N logged batches.")
    in_memory: bool = Field(default=False, description="No data dir, nothing durable (tests).")

    @field_validator("tokens", mode="before")
    @classmethod
    def _tokens_from_env(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                try:
                    return json.loads(text)
                except json.JSONDecodeError as exc:
                    raise ValueError(f"tokens: not a JSON list of strings ({exc.msg})") from None
            return [text] if text else []
        return value

    @field_validator("tokens")
    @classmethod
    def _tokens_well_formed(cls, value: list[str]) -> list[str]:
        for n, entry in enumerate(value):
            parse_token_entry(entry, f"tokens[{n}]")
        return value

    def token_table(self) -> TokenTable:
        """The parsed tokens of ``tokens`` and ``token_file``; InputError names a bad or unreadable file."""
        raw: list[tuple[str, frozenset[str] | None]] = []
        for n, entry in enumerate(self.tokens):
            parsed = parse_token_entry(entry, f"tokens[{n}]")
            if parsed is not None:
                raw.append(parsed)
        if self.token_file is not None:
            try:
                text = Path(self.token_file).read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError) as exc:
                raise InputError(f"cannot read token file {str(self.token_file)!r}: {exc}",
                                 field="token_file") from None
            found = 0
            for lineno, line in enumerate(text.splitlines(), start=1):
                parsed = parse_token_entry(line, f"{self.token_file} line {lineno}")
                if parsed is not None:
                    raw.append(parsed)
                    found += 1
            if not found:
                raise InputError(f"token file {str(self.token_file)!r} holds no token", field="token_file")
        merged: dict[str, frozenset[str] | None] = {}
        for token, sessions in raw:
            if token in merged:
                old = merged[token]
                merged[token] = None if old is None or sessions is None else old | sessions
            else:
                merged[token] = sessions
        return TokenTable([
            TokenEntry(hashlib.sha256(token.encode("utf-8")).digest(), sessions, f"token #{n}")
            for n, (token, sessions) in enumerate(merged.items(), start=1)
        ])


def require_token_for_host(settings: Settings) -> None:
    """Refuse to serve a non-loopback address (anything but 127.0.0.0/8, ::1, localhost) without a token."""
    if _is_loopback(settings.host):
        return
    if not settings.tokens and settings.token_file is None:
        raise InputError(
            f"binding a non-loopback address ({settings.host}) requires --token or --token-file",
            field="host")

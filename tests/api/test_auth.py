"""Bearer tokens: 401 without a valid one (and no trace in any log), 403 outside a token's sessions."""

from __future__ import annotations

import logging

import pytest

from api.config import Settings, require_token_for_host
from backend.errors import InputError
from tests.api.helpers import make_settings, open_client, square_loop

ADMIN, SCOPED = "admin-token-0123456789", "scoped-token-abcdefgh"


@pytest.fixture
def secured(tmp_path):
    token_file = tmp_path / "tokens"
    token_file.write_text(f"# the scoped robot team\n{SCOPED} [alpha]\n\n")
    settings = make_settings(tmp_path / "data", tokens=[ADMIN], token_file=token_file)
    with open_client(settings) as client:
        client.post("/v1/sessions", json={"name": "alpha"}, headers=auth(ADMIN))
        yield client


def auth(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def factor_count(client, session="default") -> int:
    return client.get(f"/v1/sessions/{session}", headers=auth(ADMIN)).json()["factors"]


@pytest.mark.parametrize("headers", [{}, auth("wrong"), auth(ADMIN + "x"), {"Authorization": ADMIN},
                                     {"Authorization": f"Basic {ADMIN}"}])
def test_without_a_valid_token_401_and_nothing_changes(secured, headers, caplog):
    with caplog.at_level(logging.DEBUG):
        response = secured.post("/v1/sessions/default/factors", json={"factors": square_loop()},
                                headers=headers)
    assert response.status_code == 401
    assert response.json()["error"]["code"] == "unauthorized"
    assert response.headers["www-authenticate"] == "Bearer"
    assert not [r for r in caplog.records if r.name.startswith(("api", "uvicorn", "backend"))]
    assert factor_count(secured) == 0
    assert secured.get("/v1/sessions/default/trajectory", headers=headers).status_code == 401
    assert secured.get("/v1/sessions", headers=headers).status_code == 401
    assert secured.get("/metrics", headers=headers).status_code == 401


def test_401_comes_before_anything_reads_the_body(secured):
    garbage = secured.post("/v1/sessions/default/factors", content=b"{not json",
                           headers={"content-type": "application/json"})
    assert garbage.status_code == 401
    huge = secured.post("/v1/sessions/default/factors", content=b" " * (33 * 1024 * 1024))
    assert huge.status_code == 401
    assert secured.get("/v1/no/such/path").status_code == 401
    assert secured.get("/v1/no/such/path", headers=auth(ADMIN)).status_code == 404


def test_authorised_requests_are_logged(secured, caplog):
    with caplog.at_level(logging.INFO, logger="api.access"):
        assert secured.post("/v1/sessions/default/factors", json={"factors": square_loop()},
                            headers=auth(ADMIN)).status_code == 200
    lines = [r.getMessage() for r in caplog.records if r.name == "api.access"]
    assert len(lines) == 1 and "POST /v1/sessions/default/factors 200" in lines[0]
    assert ADMIN not in lines[0] and "token #" in lines[0]
    assert factor_count(secured) == 6


def test_scoped_token(secured):
    ok = secured.post("/v1/sessions/alpha/factors", json={"factors": square_loop()}, headers=auth(SCOPED))
    assert ok.status_code == 200
    other = secured.post("/v1/sessions/default/factors", json={"factors": square_loop()}, headers=auth(SCOPED))
    assert other.status_code == 403 and other.json()["error"]["field"] == "session"
    assert factor_count(secured, "default") == 0
    listed = secured.get("/v1/sessions", headers=auth(SCOPED)).json()
    assert listed == {"sessions": [{"name": "alpha"}]}
    assert secured.post("/v1/sessions", json={"name": "beta"}, headers=auth(SCOPED)).status_code == 403
    assert secured.get("/v1/sessions/beta", headers=auth(ADMIN)).status_code == 404


def test_health_and_docs_need_no_token(secured):
    assert secured.get("/healthz").status_code == 200
    assert secured.get("/openapi.json").status_code == 200


def test_token_table_parsing(tmp_path):
    path = tmp_path / "tokens"
    path.write_text("a-token\nb-token s1, s2\nc-token [s3]  # comment\n# nothing\n")
    table = Settings(token_file=path, tokens=["d-token [s1]"]).token_table()
    assert len(table) == 4
    assert table.check("a-token", "anything")[0] == "ok"
    assert table.check("b-token", "s2")[0] == "ok" and table.check("b-token", "s3")[0] == "forbidden"
    assert table.check("c-token", "s3")[0] == "ok"
    assert table.check("d-token", "s1")[0] == "ok" and table.check("d-token", None)[0] == "ok"
    assert table.check(None, "s1")[0] == "unauthenticated"
    assert table.check("", None)[0] == "unauthenticated"
    assert not Settings().token_table()
    path.write_text("# only comments\n")
    with pytest.raises(InputError, match="no token"):
        Settings(token_file=path).token_table()
    path.write_text("tok [bad name!]\n")
    with pytest.raises(InputError, match="line 1"):
        Settings(token_file=path).token_table()


def test_non_loopback_needs_a_token(tmp_path):
    for host in ("127.0.0.1", "127.3.4.5", "::1", "[::1]", "localhost"):
        require_token_for_host(Settings(host=host))
    for host in ("0.0.0.0", "192.168.1.5", "::", "example.org"):
        with pytest.raises(InputError, match="requires --token or --token-file"):
            require_token_for_host(Settings(host=host))
        require_token_for_host(Settings(host=host, tokens=["t"]))
        require_token_for_host(Settings(host=host, token_file=tmp_path / "tokens"))
    with pytest.raises(InputError):
        open_client(make_settings(None, host="0.0.0.0"))


def test_tokens_from_the_environment(monkeypatch):
    monkeypatch.setenv("POSEGRAPHD_TOKENS", '["one", "two s1,s2"]')
    monkeypatch.setenv("POSEGRAPHD_PORT", "9001")
    settings = Settings()
    assert settings.tokens == ["one", "two s1,s2"] and settings.port == 9001
    monkeypatch.setenv("POSEGRAPHD_TOKENS", "single-token")
    assert Settings().tokens == ["single-token"]

"""The store factory asks the backends (reference_cache/backends/*.py declare their URL schemes): a folder opens
the SQLite backend, each declared scheme its backend, any other URL is refused naming what exists -- by the factory
and, at start-up, by the service's settings."""

from __future__ import annotations

import pytest

from reference_cache.backends import postgres, sqlite
from reference_cache.stores import backend_of, is_url, open_store, safe_location, url_backends
from service.api.settings import Settings


def test_a_folder_is_the_sqlite_backend_and_each_scheme_its_declaring_backend(tmp_path):
    assert not is_url(tmp_path / "cache") and backend_of(tmp_path / "cache") is sqlite
    assert backend_of("postgresql://u@h/db") is postgres and backend_of("postgres://u@h/db") is postgres
    assert url_backends() == {"postgresql": postgres, "postgres": postgres}  # only modules that declare schemes
    with open_store(tmp_path / "cache") as store:
        assert type(store).__name__ == "SQLiteReferenceStore" and store.count() == 0


def test_an_undeclared_scheme_is_refused_by_the_factory_and_the_settings(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # before backends: "s3://bucket/cache" opened a folder "s3:/bucket/cache" here
    with pytest.raises(ValueError, match=r"no reference store backend opens s3:// URLs .*postgresql://"):
        open_store("s3://bucket/cache")
    assert list(tmp_path.iterdir()) == []  # not taken for a folder either
    with pytest.raises(ValueError, match="s3://"):
        Settings.from_env(store_url="s3://bucket/cache")
    assert Settings.from_env(store_url=str(tmp_path / "c")).cache_dir == tmp_path / "c"  # a folder: cache_dir


def test_a_logged_location_has_no_password():
    assert safe_location("postgresql://marloc:hunter2@db:5432/marloc") == "postgresql://marloc:***@db:5432/marloc"
    assert safe_location("/var/lib/marloc/cache") == "/var/lib/marloc/cache"

"""Service settings: DEEPSIM_* environment, derived values, one-line errors for bad values."""

import pytest

from service.cli import main
from service.core.settings import Settings


def test_environment_and_derived_values(monkeypatch, tmp_path):
    monkeypatch.setenv("DEEPSIM_PORT", "8123")
    monkeypatch.setenv("DEEPSIM_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("DEEPSIM_CPU_BUDGET", "8")
    monkeypatch.setenv("DEEPSIM_API_KEY", "")
    monkeypatch.setenv("DEEPSIM_JOB_TIME_LIMIT_S", "100")
    s = Settings()
    assert s.port == 8123 and s.data_dir == tmp_path
    assert s.workers == 4 and s.threads_per_worker == 2  # budget / 2 workers of 2 threads
    assert s.api_key is None  # an empty key means no key, not a key that nothing matches
    assert s.visibility_timeout_s == 700  # longer than the longest job
    monkeypatch.setenv("DEEPSIM_WORKERS", "8")
    assert Settings().threads_per_worker == 1


def test_bad_setting_is_one_line_exit_2(monkeypatch, capsys):
    monkeypatch.setenv("DEEPSIM_QUEUE_SIZE", "0")
    assert main(["serve"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("deepsim: error: DEEPSIM_QUEUE_SIZE:")
    monkeypatch.setenv("DEEPSIM_QUEUE_SIZE", "4")
    monkeypatch.setenv("DEEPSIM_BACKEND", "kafka")
    assert main(["worker"]) == 2
    assert "DEEPSIM_BACKEND" in capsys.readouterr().err


@pytest.mark.parametrize("value", ["abc", "-1", "70000"])
def test_port_values(monkeypatch, value):
    monkeypatch.setenv("DEEPSIM_PORT", value)
    with pytest.raises(ValueError):
        Settings()


def test_cost_cache_setting_reaches_the_matcher(monkeypatch):
    """DEEPSIM_COST_CACHE_MB sets the disk the service's matches may fill with kept costs; a
    negative value is refused."""
    from service.core.request import MatchParams
    from service.core.settings import get_settings
    from service.plan import config_for

    monkeypatch.setenv("DEEPSIM_COST_CACHE_MB", "0")
    get_settings.cache_clear()
    try:
        assert config_for(MatchParams(model="ncc")).cost_cache_mb == 0
    finally:
        get_settings.cache_clear()
    monkeypatch.setenv("DEEPSIM_COST_CACHE_MB", "-1")
    with pytest.raises(ValueError):
        Settings()

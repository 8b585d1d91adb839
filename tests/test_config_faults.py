"""Config input an attacker may hand in (issue 29): alias bombs, deep nesting, devices and FIFOs,
huge numbers and values, strings for numbers. uav_marl only: no torch."""

from __future__ import annotations

import os
import threading
import time

import pytest

from uav_marl.config import ConfigError, EnvConfig, from_mapping, load_yaml, parse_set_option


def _alias_bomb(levels: int) -> str:
    """A flow-style YAML list of ``levels`` anchors, each nine aliases of the one before (9**levels values)."""
    items = ["&l0 [" + ", ".join(["x"] * 9) + "]"]
    items += [f"&l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]" for i in range(1, levels)]
    return "[" + ", ".join(items) + "]"


def _refused(call) -> str:
    started = time.perf_counter()
    with pytest.raises(ConfigError) as err:
        call()
    assert time.perf_counter() - started < 5
    return str(err.value)


def test_a_yaml_alias_bomb_is_refused_before_it_expands(tmp_path):
    bomb = _alias_bomb(6)  # 9**6 = 531441 values from 200 bytes
    message = _refused(lambda: from_mapping(EnvConfig, dict([parse_set_option(f"num_users={bomb}")])))
    assert message == "--set num_users: the value is refused: it expands (aliases followed) to more than 100000 values"
    (tmp_path / "bomb.yaml").write_text(f"num_users: {bomb}\n")
    message = _refused(lambda: load_yaml(tmp_path / "bomb.yaml"))
    assert "expands (aliases followed) to more than 100000 values" in message


def test_deeply_nested_yaml_is_refused_without_a_recursion_error(tmp_path):
    deep = "[" * 5000 + "]" * 5000
    assert _refused(lambda: parse_set_option(f"num_users={deep}")) == (
        "--set num_users: the value is refused: it nests deeper than 32 levels")
    (tmp_path / "deep.yaml").write_text(f"num_users: {deep}\n")
    assert "nests deeper than 32 levels" in _refused(lambda: load_yaml(tmp_path / "deep.yaml"))


@pytest.mark.parametrize("device", ["/dev/zero", "/dev/urandom"])
def test_a_device_as_config_file_is_refused_unread(device):
    assert _refused(lambda: load_yaml(device)) == (
        f"config file {device} is refused: it is not a regular file (a device, FIFO or socket)")


def test_a_fifo_as_config_file_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "config.yaml"
    os.mkfifo(fifo)

    def release_a_blocked_reader():  # without the check the open blocks until a writer comes: end the test
        time.sleep(1)
        try:
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        except OSError:  # ENXIO: no reader is waiting
            pass

    thread = threading.Thread(target=release_a_blocked_reader, daemon=True)
    started = time.perf_counter()
    thread.start()
    assert "is not a regular file" in _refused(lambda: load_yaml(fifo))
    assert time.perf_counter() - started < 1
    thread.join(timeout=10)


def test_a_large_config_file_is_refused(tmp_path):
    big = tmp_path / "big.yaml"
    big.write_text("# padding\n" * 200_000)  # 2 MB of comments
    assert _refused(lambda: load_yaml(big)) == f"config file {big} is refused: it is larger than 1048576 bytes"


def test_an_error_echoes_a_huge_value_within_bounds():
    for value in ("x" * 100_000, [list(range(1000))] * 1000, 10**5000):
        message = _refused(lambda value=value: from_mapping(EnvConfig, {"area_size_m": value}))
        assert message.startswith("area_size_m: ") and len(message) < 400, message[:400]
    assert "an integer of about 5001 digits" in _refused(lambda: EnvConfig(num_users=10**5000))
    assert _refused(lambda: parse_set_option("area_size_m=" + "x" * 100_000)) == (
        "--set area_size_m: the value is refused: a value of 100000 characters; at most 4096 are read")


def test_a_number_of_5000_digits_is_one_config_error():
    assert _refused(lambda: parse_set_option("num_users=" + "9" * 5000)) == (
        "--set num_users: the value is refused: a value of 5000 characters; at most 4096 are read")
    with pytest.raises(ConfigError, match=r"num_users: an integer of about 400\d digits is out of range"):
        from_mapping(EnvConfig, dict([parse_set_option("num_users=" + "9" * 4000)]))


@pytest.mark.parametrize("text", ["'１２３'", "'١٢٣'", "' 200 '", "'200'", '"1e3"'])
def test_a_string_is_not_a_number_in_any_field(text):
    key, value = parse_set_option(f"area_size_m={text}")
    assert isinstance(value, str)
    assert _refused(lambda: from_mapping(EnvConfig, {key: value})).startswith(
        "area_size_m: expected a number in [1, 100000], got ")


def test_numbers_with_an_exponent_and_no_dot_are_read_as_numbers():
    assert parse_set_option("bandwidth_hz=1e6") == ("bandwidth_hz", 1e6)
    assert from_mapping(EnvConfig, dict([parse_set_option("bandwidth_hz=2E+6")])).bandwidth_hz == 2e6

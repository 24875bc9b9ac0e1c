"""Fuzzing the config loader: mutated YAML texts and random bytes.

Invariant: ``load_config`` returns a config or raises one one-line ``ConfigError`` naming
the file; never any other exception (hypothesis, derandomized, 2000 examples).
"""

from __future__ import annotations

import re
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ballbot_rt.app.robot import load_robot_config
from ballbot_rt.config import HwConfig
from ballbot_rt.errors import ConfigError

from ..conftest import HW_YAML

GOOD = HW_YAML.read_text(encoding="utf-8")
# Without comments most mutations land on keys, values and structure.
BARE = (
    "\n".join(
        re.sub(r"\s+#.*$", "", line)
        for line in GOOD.splitlines()
        if not line.lstrip().startswith("#")
    )
    + "\n"
)
LINES = BARE.splitlines(keepends=True)

YAML_BITS = st.sampled_from(
    ["[", "]", "{", "}", ":", ": ", ",", "- ", "&a ", "*a", "!!binary ", "!!python/object ",
     "<<: ", "? ", "~", ".inf", "-.inf", ".nan", "1e400", "0x7FF", "0o17", "1_000", "yes",
     "null", "'", '"', "|", ">", "#", "%YAML 1.1\n", "---\n", "...\n", "\t", "\n", "  ",
     "\x00", "\x85", "\ufeff", "é", "9" * 50, "-1", "1.0e+300", "2001-01-01", "=", "@", "`"]
)  # fmt: skip
FRAGMENT = st.one_of(YAML_BITS, st.text(max_size=12))


@st.composite
def mutated_yaml(draw) -> bytes:
    lines = list(draw(st.sampled_from([LINES, GOOD.splitlines(keepends=True)])))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["replace", "insert", "delete", "duplicate", "swap", "indent"]))
        i = draw(st.integers(0, len(lines) - 1))
        line = lines[i]
        if op == "replace" and line:
            a = draw(st.integers(0, len(line)))
            b = draw(st.integers(a, min(len(line), a + 8)))
            lines[i] = line[:a] + draw(FRAGMENT) + line[b:]
        elif op == "insert":
            a = draw(st.integers(0, len(line)))
            lines[i] = line[:a] + draw(FRAGMENT) + line[a:]
        elif op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(draw(st.integers(0, len(lines))), line)
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        else:
            lines[i] = " " * draw(st.integers(1, 5)) + line
        if not lines:
            break
    text = "".join(lines)
    encoding = draw(st.sampled_from(["utf-8"] * 8 + ["latin-1", "utf-16"]))
    return text.encode(encoding, errors="replace")


INPUTS = st.one_of(
    mutated_yaml(),
    st.binary(max_size=512),
    st.text(max_size=200).map(lambda s: s.encode("utf-8", errors="surrogatepass")),
)


@pytest.fixture(scope="module")
def workdir():
    d = Path(tempfile.mkdtemp(prefix="fuzz-config-"))
    shutil.copy(HW_YAML.parent / "ballbot.dbc", d / "ballbot.dbc")
    yield d
    shutil.rmtree(d)


@pytest.mark.slow  # ~10 s of CPU (2000 examples); still run by plain `pytest -q`
@settings(
    max_examples=2000,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=INPUTS)
def test_loader_returns_a_config_or_one_line(workdir, data: bytes) -> None:
    path = workdir / "hw.yaml"
    path.write_bytes(data)
    try:
        cfg = load_robot_config(path)
    except ConfigError as exc:
        msg = str(exc)
        assert msg.startswith(str(path)) and "\n" not in msg and len(msg) < 1000, msg
    else:
        assert isinstance(cfg, HwConfig)

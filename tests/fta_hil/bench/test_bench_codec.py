"""``fta-hil bench codec``: this codec's encode + parse against pymavlink's, source and compiled."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence

import pytest

from bridge.accel import status
from fta_hil.bench.codec import bench_codec
from fta_hil.cli import main

_KEYS: Sequence[str] = [f"{w}_{p}_us" for w in ("ours", "pymavlink") for p in ("encode", "parse", "total")]


def test_bench_codec_sanity() -> None:
    res = bench_codec(n=100, repeats=1)
    assert set(res) == {*_KEYS, "speedup"}
    assert all(math.isfinite(v) and v > 0 for v in res.values())
    assert res["speedup"] == res["pymavlink_total_us"] / res["ours_total_us"]
    with pytest.raises(ValueError, match="n = 0"):
        bench_codec(n=0)


def test_cli_bench_codec_quick(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "codec", "--quick", "--json"]) == 0
    out = capsys.readouterr().out
    table, _, figures = out.partition("\n{")
    runs = json.loads("{" + figures)
    assert set(runs) == {"source", "compiled"}
    assert set(runs["source"]) == {*_KEYS, "speedup"} and runs["source"]["ours_total_us"] > 0
    assert (runs["compiled"] is not None) == status()["compiled"]
    assert "this codec, source" in table and "pymavlink total" in table

"""The side-by-side benchmark machinery (nmr6d.study.abtest): variants, and every image sent to
every variant in a rotating order after one warm-up call each."""

from __future__ import annotations

from pathlib import Path

from nmr6d.study.abtest import interleaved, variants


class _Fake:
    def __init__(self, name: str, log: list):
        self.name, self.log, self.closed = name, log, False

    def send(self, iid: str) -> dict:
        self.log.append((self.name, iid))
        return {"seconds": len(self.log), "result": f"{self.name}:{iid}"}

    def close(self) -> None:
        self.closed = True


def test_variants_and_the_rotating_order(tmp_path: Path):
    v = variants(str(tmp_path), Path("/here"), ['p3={"stop_patience": 3}'])
    assert v == {"baseline": (tmp_path.resolve(), {}), "this": (Path("/here"), {}),
                 "p3": (Path("/here"), {"stop_patience": 3})}
    assert list(variants(None, Path("/here"), [], this=False)) == []
    log: list = []
    ws = {n: _Fake(n, log) for n in ("a", "b")}
    vals, results, loads = interleaved(ws, ["i", "j"], 2)
    assert log == [("a", "i"), ("b", "i"),  # warm-up
                   ("a", "i"), ("b", "i"), ("b", "j"), ("a", "j"),  # pass 1
                   ("b", "i"), ("a", "i"), ("a", "j"), ("b", "j")]  # pass 2
    assert vals["seconds"]["b"]["j"] == [5, 10] and vals["seconds"]["a"]["i"] == [3, 8]
    assert results == {"a": {"i": "a:i", "j": "a:j"}, "b": {"i": "b:i", "j": "b:j"}}
    assert len(loads) == 2 and all(w.closed for w in ws.values())

"""benchmarks/latency.py --interleave: val frames spread over the calibration, in drive order."""

from __future__ import annotations

from types import SimpleNamespace

from tests._benchmarks import load_benchmark

latency = load_benchmark("latency")


def test_interleaved_measures_one_frame_every_few_clouds_in_order(monkeypatch) -> None:
    measured: list[int] = []

    def fake_measure(model, index, cloud):
        measured.append(index)
        return [latency.ValRun(index, None, None, [], 0.0)]

    monkeypatch.setattr(latency, "measure_frame", fake_measure)
    val = latency.ValDrive(None, [SimpleNamespace(cloud=None)] * 3, clouds=10)  # every 3rd cloud
    for _ in range(10):
        val()
    assert measured == [0, 1, 2]  # after clouds 3, 6 and 9, in drive order
    assert not val.next_frame()  # the drive is done; nothing is measured twice
    short = latency.ValDrive(None, [SimpleNamespace(cloud=None)] * 4, clouds=2)  # more frames than clouds
    short(), short()
    assert [r.frame for r in short.runs] == [0, 1]
    while short.next_frame():  # the rest after the calibration
        pass
    assert [r.frame for r in short.runs] == [0, 1, 2, 3]

"""Give an old detector checkpoint the ``input`` record (what the network saw per
full-resolution camera pixel, :mod:`nmr6d.resolution`), weights unchanged.

    python experiments/add_input_record.py CKPT --data-scale 0.25 [--out NEW]

``--data-scale``: the training images' scale of the 3384 x 2710 Kaggle frame (0.25 for
``nmr6d synth``'s default, 1.0 for real Kaggle frames). Without ``--out`` the file is replaced
atomically. A checkpoint that already has a record is refused unless it says the same. How
``nmr6d/assets/detector_demo.pt`` got its record (it was trained on quarter-scale synthetic
frames, ``experiments/make_demo_detector.py``)::

    python experiments/add_input_record.py nmr6d/assets/detector_demo.pt --data-scale 0.25
"""

from __future__ import annotations

import argparse
import sys

import torch

from nmr6d.checkpoint import atomic_torch_save, checkpoint_file, load_checkpoint
from nmr6d.detector import DetectorConfig
from nmr6d.geometry import Intrinsics
from nmr6d.resolution import INPUT_KEY, input_record


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ckpt")
    ap.add_argument("--data-scale", type=float, required=True,
                    help="the training images' scale of the full-resolution Kaggle frame")
    ap.add_argument("--out", default=None, help="write here (default: replace CKPT)")
    a = ap.parse_args(argv)
    src = checkpoint_file(a.ckpt)
    ck = load_checkpoint(src)
    raw = torch.load(src, map_location="cpu", weights_only=True)  # every key, as stored
    rec = input_record(DetectorConfig.from_dict(ck["config"]), Intrinsics.kaggle(a.data_scale))
    if INPUT_KEY in raw and raw[INPUT_KEY] != rec:
        print(f"{src}: already records {raw[INPUT_KEY]}, not {rec}", file=sys.stderr)
        return 2
    raw[INPUT_KEY] = rec
    atomic_torch_save(raw, a.out or src)
    print(f"{a.out or src}: input record {rec}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

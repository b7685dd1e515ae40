"""Record training keyframes along oracle drives of the closed-loop scenarios.

The hazard scenarios test situations the ``train`` recipe seldom shows (see
``mural.closedloop.recording``). This writes a frame cache of keyframes from drives at seeds
disjoint from the evaluation ones (from 1000 on), which ``benchmarks/train_baselines.py``
adds to the ``train`` recipe for the ``mural_pp_drive`` run. A finished cache with the same
settings, recorded in the same scenarios with the same planner, is kept, not recorded again;
any other is recorded again (``mural.closedloop.recording.drives_key``).

    python benchmarks/drive_frames.py --out cache/drive_train
    python benchmarks/drive_frames.py --out cache/drive_train2 --dense-every 0.5  # mural_pp_vel
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Iterator

from tqdm import tqdm

from mural.closedloop.recording import (
    FIRST_SELECTION_SEED,
    FIRST_TRAINING_SEED,
    RecordingError,
    check_training_seed,
    drives_key,
    how_drives_differ,
    record_drive,
)
from mural.closedloop.scenarios import HAZARD_SCENARIOS
from mural.data.dataset import cache_frames, cache_key
from mural.types import Frame

SCENARIOS = (*HAZARD_SCENARIOS, "dense_urban")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="cache/drive_train", help="frame cache folder to write")
    p.add_argument("--scenarios", default=",".join(SCENARIOS))
    p.add_argument("--seeds", type=int, default=6, help="drives per scenario (default 6)")
    p.add_argument("--first-seed", type=int, default=FIRST_TRAINING_SEED,
                   help=f"the first drive's seed (default {FIRST_TRAINING_SEED}; training drives "
                   f"lie in {FIRST_TRAINING_SEED}-{FIRST_SELECTION_SEED - 1})")
    p.add_argument("--every", type=float, default=2.0,
                   help="seconds between kept keyframes while no hazard is near (default 2)")
    p.add_argument("--near-every", type=float, default=0.3,
                   help="seconds between kept keyframes while a hazard is near (default 0.3)")
    p.add_argument("--dense-every", type=float, default=None,
                   help="seconds between kept keyframes in dense_urban, which has no hazard "
                   "(default: --every)")
    args = p.parse_args(argv)
    scenarios = [s for s in args.scenarios.split(",") if s]
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    if args.seeds < 1:
        p.error(f"--seeds must be at least 1, got {args.seeds}")
    try:  # before any drive: record_drive would refuse a bad seed only when it comes up
        for seed in (seeds[0], seeds[-1]):
            check_training_seed(seed)
    except RecordingError as err:
        p.error(f"--first-seed {args.first_seed} --seeds {args.seeds}: {err}")
    key = drives_key(scenarios, seeds, args.every, args.near_every, args.dense_every)
    old = cache_key(args.out)
    if old == key:
        print(f"{args.out}: already holds these drives")
        return 0
    if old:
        print(f"{args.out}: holds other drives ({how_drives_differ(old, key)}); recording again")
    per: Counter[str] = Counter()

    def drives() -> Iterator[Frame]:
        # one drive's keyframes in memory at a time: 36 hazard drives kept every 0.1 s near
        # the hazard filled the 24 GB of RAM here before the first was written
        for name, seed in tqdm([(s, k) for s in scenarios for k in seeds], desc="drives"):
            every = args.dense_every if name == "dense_urban" and args.dense_every else args.every
            for frame in record_drive(name, seed, every, min(args.near_every, every)):
                per[name] += 1
                yield frame

    cache_frames(drives(), args.out, key)
    print(f"wrote {sum(per.values())} keyframes to {args.out}: {dict(per)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Train the reference runs on the simulated benchmark, one after another, resumably.

Each run is a :class:`Run` (config, pillar sizes trained together, shared BN, and an
epoch count where it differs from the config's); a finished run (its ``model.safetensors``
exists) is skipped, an interrupted one resumes from its last checkpoint, so re-running this
script after a stop loses nothing. The recipe of every run is its config file plus the
resolutions listed here; the run folder keeps the effective config (``run_config.json``) and
the per-step log (``log.jsonl``).

    python benchmarks/train_baselines.py --runs pp_0.250 pp_0.320 pp_0.500 mural_pp
"""

from __future__ import annotations

import argparse
import math
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from mural.atomic import atomic_write_bytes
from mural.train.config import load_run_config
from mural.train.trainer import run_training

REPO = Path(__file__).resolve().parents[1]


class InitError(RuntimeError):
    """A run's starting weights that cannot be had (the message says why)."""


@dataclass(frozen=True)
class Run:
    config: str
    sizes: list[float]  # pillar sizes trained together
    shared_bn: bool = False
    epochs: int | None = None  # None: the config's
    # a run whose final weights start this one (fine-tuning), or a repository-relative
    # .safetensors: a shipped model, whose synthesized slots a run can then train; as
    # PATH@REV, that file as committed at git revision REV (a shipped file this run replaced)
    init_from: str | None = None
    lr: float | None = None  # peak of the one-cycle schedule; None: the config's
    extra_caches: tuple[str, ...] = ()  # frame caches added to the data (repo-relative)
    code_weights: tuple[float, ...] | None = None  # the head's regression weights; None: config's
    record: tuple[str, ...] = ()  # the drive_frames.py arguments that write its extra caches
    rotation: float | None = None  # the augmentation's largest global rotation (rad); None: config's
    attribute_leak: float | None = None  # the head's attribute branches' leak; None: config's
    train_only: tuple[str, ...] | None = None  # module paths trained, the rest frozen; None: all

    @property
    def starts_from_file(self) -> bool:
        return self.init_from is not None and self.init_from.partition("@")[0].endswith(".safetensors")

    def init_file(self, runs_dir: Path) -> Path:
        """The weights file this run starts from; a PATH@REV one is taken out of git into
        ``runs_dir/.init`` (with its JSON beside it) the first time."""
        assert self.init_from is not None and self.starts_from_file
        path, _, rev = self.init_from.partition("@")
        if not rev:
            return REPO / path
        out = runs_dir / ".init" / f"{Path(path).stem}@{rev}.safetensors"
        for src, dst in ((path, out), (path.removesuffix(".safetensors") + ".json",
                                       out.with_suffix(".json"))):
            if not dst.exists():
                blob = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:{src}"],
                                      capture_output=True, check=False)
                if blob.returncode:
                    raise InitError(f"init_from {self.init_from}: git cannot show {rev}:{src} "
                                     f"({blob.stderr.decode().strip()}); a full clone has it")
                atomic_write_bytes(dst, blob.stdout)
        return out

    def record_commands(self) -> list[str]:
        return [f"python benchmarks/drive_frames.py {a}" for a in self.record]

    def train_overrides(self, runs_dir: Path) -> dict[str, object]:
        out: dict[str, object] = {}
        if self.epochs is not None:
            out["epochs"] = self.epochs
        if self.lr is not None:
            out["lr"] = self.lr
        if self.init_from is not None:
            out["init_from"] = str(self.init_file(runs_dir) if self.starts_from_file
                                   else runs_dir / self.init_from / "model.safetensors")
        if self.rotation is not None:
            out["augment"] = self.augment_with_rotation()
        if self.train_only is not None:
            out["train_only"] = list(self.train_only)
        return out

    def augment_with_rotation(self) -> dict[str, object]:
        """The config's augmentation with ``rotation`` replaced (an override replaces the
        whole section, so the other steps are carried over from the file)."""
        augment = load_run_config(REPO / self.config).train.augment
        if augment is None:
            raise InitError(f"{self.config} has no augmentation to set the rotation of")
        return {**augment.model_dump(mode="json"), "rotation": self.rotation}

    def head_overrides(self) -> dict[str, object]:
        out: dict[str, object] = {}
        if self.code_weights:
            out["code_weights"] = list(self.code_weights)
        if self.attribute_leak is not None:
            out["attribute_leak"] = self.attribute_leak
        return out

    def data_overrides(self) -> dict[str, object]:
        return {"extra_caches": [str(REPO / c) for c in self.extra_caches]} if self.extra_caches else {}


PP, PN, CP = ("configs/pointpillars_synth.yaml", "configs/pillarnet_synth.yaml",
              "configs/centerpoint_synth.yaml")
ALL = [0.25, 0.32, 0.5]

# drive4's recordings: all three hazards at seeds 1000-1015 kept every 0.4 s while near, and
# dense urban every 0.5 s (8 drives), under the moved truck and record version 5
DRIVE4_RECORD = ("--out cache/drive_hazards4 --scenarios truck,jaywalker,merge --seeds 16 "
                 "--near-every 0.4",
                 "--out cache/drive_dense2 --scenarios dense_urban --seeds 8 --dense-every 0.5")
# drive5's: the hazards at seeds 1000-1023 kept every 0.3 s while near, and drive4's dense urban
DRIVE5_RECORD = ("--out cache/drive_hazards5 --scenarios truck,jaywalker,merge --seeds 24 "
                 "--near-every 0.3", DRIVE4_RECORD[1])
DRIVE5_CACHES = ("cache/drive_hazards5", "cache/drive_dense2")
# drive7's: the same hazards and spacing at 24 new seeds (1024-1047), drive4's dense urban
DRIVE7_RECORD = ("--out cache/drive_hazards7 --scenarios truck,jaywalker,merge --seeds 24 "
                 "--first-seed 1024 --near-every 0.3", DRIVE4_RECORD[1])
DRIVE7_CACHES = ("cache/drive_hazards7", "cache/drive_dense2")

RUNS: dict[str, Run] = {
    # In priority order. Fixed-resolution PointPillars baselines, one model per pillar size.
    "pp_0.250": Run(PP, [0.25]),
    "pp_0.320": Run(PP, [0.32]),
    "pp_0.500": Run(PP, [0.5]),
    # MURAL: one model for all three (resolution-aware BN), and the shared-BN ablation.
    "mural_pp": Run(PP, ALL),
    "mural_pp_sharedbn": Run(PP, ALL, shared_bn=True),
    # The cheaper MURAL recipe used while the from-scratch run above is out of reach on two
    # cores: the finest baseline's weights, BatchNorm copied into every slot, then two
    # epochs of multi-resolution training (so 10 epochs at 0.25 m, 2 at 0.32 and 0.5 m).
    "mural_pp_ft": Run(PP, ALL, epochs=2, init_from="pp_0.250"),
    # Its shared-BN ablation: the same start and schedule, one BatchNorm for all sizes.
    "mural_pp_sharedbn_ft": Run(PP, ALL, shared_bn=True, epochs=2, init_from="pp_0.250"),
    # A second, gentler cycle on top of mural_pp_ft (peak LR a third of the first), for the
    # 0.25 m gap that run leaves: the fine-tune's steps at full LR pull the 0.25 m weights
    # towards the coarser sizes. (The runs of 2026-12-15 started from the then shipped
    # mural_pp_synth / pillarnet_synth, whose trained slots are those runs' final weights.)
    "mural_pp_ft2": Run(PP, ALL, epochs=2, init_from="mural_pp_ft", lr=0.001),
    # The closed loop's model: mural_pp_ft, one more gentle cycle on the train recipe plus
    # keyframes of oracle drives through the closed-loop scenarios at seeds 1000-1005
    # (evaluation uses 0-9), recorded by benchmarks/drive_frames.py first.
    # (its drives were recorded before the truck's trigger moved 3 m earlier and the planner
    # stopped for still boxes centred in its lane, on 2026-12-17: a recording now differs in
    # the truck drives at least, and so would a retrained model, slightly)
    "mural_pp_drive": Run(PP, ALL, epochs=1, init_from="mural_pp_ft", lr=0.001,
                          extra_caches=("cache/drive_train",), record=("--out cache/drive_train",)),
    # mural_pp_drive with velocity weighted as much as the box (CenterPoint's 0.2 left the
    # small model's velocities near zero for crossing traffic: devkit mAVE 2.6 m/s), two more
    # gentle cycles, for the closed loop's crossing truck; the drives are recorded again with
    # dense_urban kept every 0.5 s (its double-parked vans, seen from close behind, got yaws
    # 45 degrees off that stalled the ego).
    "mural_pp_vel": Run(PP, ALL, epochs=2, init_from="mural_pp_drive", lr=0.001,
                        extra_caches=("cache/drive_train2",), code_weights=(1.0,) * 10,
                        record=("--out cache/drive_train2 --dense-every 0.5",)),
    # mural_pp_drive, one more gentle cycle with the hazards' first moments kept densely: the
    # closed loop's collisions come from late, low-score first detections of the emerging
    # truck / pedestrian, not from latency. Sixteen truck and jaywalker drives (seeds
    # 1000-1015) kept every 0.2 s while the hazard is near (merge left out: its car is seen
    # from the start, and its 1283 keyframes would have made the cycle 2 h here), and dense
    # urban every second (8 drives). It starts from mural_pp_drive; where that run is gone,
    # the model it shipped as: git show 69a68e1:reference/mural_pp_drive.{safetensors,json}
    # into runs/mural_pp_drive/model.*.
    # Not shipped (2026-12-17): in the closed loop MURAL collided as often (13/30: truck 8,
    # merge 4, jaywalker 1) and stalled once in dense urban, while the fixed sizes gained.
    # With the moved truck and the planner fix (record version 5) its hazards are 5/30 (truck
    # 0, merge 4, jaywalker 1) against fixed 0.5 m's 4/30: still not shipped.
    "mural_pp_drive3": Run(PP, ALL, epochs=1, init_from="mural_pp_drive", lr=0.001,
                           extra_caches=("cache/drive_hazards", "cache/drive_dense"),
                           record=("--out cache/drive_hazards --scenarios truck,jaywalker "
                                   "--seeds 16 --near-every 0.2",
                                   "--out cache/drive_dense --scenarios dense_urban --seeds 8 "
                                   "--dense-every 1")),
    # mural_pp_drive3, one more gentle cycle with merge back in: drive3 cleared the moved truck
    # (0/10) but collided with the cut-in car 4/10 and stalled once in dense urban behind a
    # parked car boxed askew. All three hazards at seeds 1000-1015 kept every 0.4 s while
    # near (half drive3's density, so the cycle stays near an hour here), dense urban every
    # 0.5 s (8 drives); recorded under the moved truck and the planner of record version 5.
    # Not shipped (2026-12-17, closed loop with its own mAVE, 1.99 m/s, as --vel-sigma): MURAL
    # hazards 8/30 (truck 2, merge 2, jaywalker 4) and dense urban 9/10 (seed 7 stalled),
    # against the shipped model's 7/30 and 10/10 (fixed 0.25 / 0.32 / 0.5 m: 18 / 12 / 9 in
    # the hazards, and fixed 0.32 m completed dense urban 10/10, 3/10 with the shipped model);
    # every MURAL hazard run is the same at the shipped model's 2.57 m/s, so the model, not
    # the tracker's trust in it, got worse at the jaywalker.
    "mural_pp_drive4": Run(PP, ALL, epochs=1, init_from="mural_pp_drive3", lr=0.001,
                           extra_caches=("cache/drive_hazards4", "cache/drive_dense2"),
                           record=DRIVE4_RECORD),
    # The shipped mural_pp_drive (as committed at 044968f) with 0.4 m trained instead of
    # synthesized: at 8 m/s (a 150 ms deadline) MURAL runs the 0.4 m slot on most hazard
    # frames, and its one collision left (merge seed 5) came from 0.4 m boxes that did not
    # see the car cut in. The slot starts from its synthesized BatchNorm; one gentle cycle on
    # drive4's recordings. Not shipped (2026-12-17): MURAL with it collided 8/30 against the
    # then shipped model's 7/30. Recorded and trained again under the planner of 2026-12-20:
    # on the evaluation seeds MURAL 0/30 (dense urban 10/10, median 38.64 s), but on the
    # selection seeds 2000-2009 (benchmarks/score_threshold.py, threshold 0.3 chosen over
    # 0.4's 7/30) 4/30 (jaywalker 1, merge 2, truck 1) against the shipped model's 0/30:
    # over all 60 hazard runs it is the worse model, so still not shipped.
    "mural_pp_drive04": Run(PP, [0.25, 0.32, 0.4, 0.5], epochs=1,
                            init_from="reference/mural_pp_drive.safetensors@044968f", lr=0.001,
                            extra_caches=("cache/drive_hazards4", "cache/drive_dense2"),
                            record=DRIVE4_RECORD),
    # The closed loop's last collisions came from the detector's reading (a cut-in read late
    # at the 0.4 m slot, pedestrians scored just under the threshold), not the tracker. So:
    # the shipped mural_pp_drive, one gentle cycle on more hazard drives (seeds 1000-1023,
    # kept every 0.3 s while near) and drive4's dense urban, about twice the steps of the
    # earlier drive cycles while still fitting in one session here.
    # Not shipped (2026-12-24, benchmarks/results/drive5_selection): over the selection seeds
    # and seeds 0-29, 9/150 hazard collisions against the shipped model's 13/150 (jaywalker
    # 0/50 against 5/50, merge 8/50 against 7/50), dense urban faster with half the false
    # positives, but 2/30 on seeds 0-9 (merge 1 and 5) and 1.17x fixed 0.25 m there.
    # (@69a68e1: the shipped closed-loop model it started from, since replaced by drive5hl)
    "mural_pp_drive5": Run(PP, ALL, epochs=1,
                           init_from="reference/mural_pp_drive.safetensors@69a68e1", lr=0.001,
                           extra_caches=DRIVE5_CACHES, record=DRIVE5_RECORD),
    # drive5 with 0.4 m trained as well, the size MURAL runs on most hazard frames at 8 m/s
    # (drive04's idea on drive5's recordings); 75 min here, plus drive5's recordings.
    # Not shipped (2026-12-24, benchmarks/results/drive54_selection, synthesized at grids
    # 224,104): it passed the selection rule (hazards 4/60, all merge; dense urban 36.04 s),
    # but on seeds 0-9 it collided with the merge car of seed 5 as the shipped model does:
    # the trained 0.4 m slot still boxes the car in its lane for the cut's first two frames.
    "mural_pp_drive54": Run(PP, [0.25, 0.32, 0.4, 0.5], epochs=1,
                            init_from="reference/mural_pp_drive.safetensors@69a68e1", lr=0.001,
                            extra_caches=DRIVE5_CACHES, record=DRIVE5_RECORD),
    # drive5, a second cycle on the same recordings at half the peak LR: drive5's one cycle
    # made the closed loop's detector better over 150 hazard runs (9 against 13; with the
    # eight sizes' slots 6), and the small models here are far from trained out (0.3 to
    # 1.3 h of CPU each). 52 min here. Judged with drive5-eight's sizes and profile (`mural
    # synthesize --grids 224,160,104,192,184`, profile_b_eight_slots.json) by the rule set
    # before its runs. Not shipped (2026-12-24, benchmarks/results/drive6_eight_selection):
    # selection hazards 3/60, dense urban 36.36 s, but 3/30 on seeds 0-9 (jaywalker 1 and 2,
    # merge 1); 7/150 in all against drive5-eight's 6 and the shipped model's 13.
    "mural_pp_drive6": Run(PP, ALL, epochs=1, init_from="mural_pp_drive5", lr=0.0005,
                           extra_caches=DRIVE5_CACHES, record=DRIVE5_RECORD),
    # drive6 with new drives instead of the same ones: drive5's cycle on new hazard drives
    # lowered the 150-run collisions (13 to 9), drive6's second cycle on the same drives did
    # not (6 to 7 with eight sizes), so this asks whether more distinct drives do. Judged as
    # drive6 was, by the rule set before its runs; 58 min here, the drives 6 min. Not shipped
    # (2026-12-24, benchmarks/closed_loop_candidate.py, benchmarks/results/
    # drive7_eight_selection): selection hazards 5/60, dense urban 36.47 s; on seeds 0-9 2/30
    # (jaywalker 1, merge 1), dense urban 1.07x fixed 0.25 m; 10/150 in all (jaywalker 8).
    "mural_pp_drive7": Run(PP, ALL, epochs=1, init_from="mural_pp_drive5", lr=0.0005,
                           extra_caches=DRIVE7_CACHES, record=DRIVE7_RECORD),
    # drive6 with the velocity weighted as the box (code weights 1 each, CenterPoint's 0.2
    # for velocity otherwise): benchmarks/hazard_evidence.py found the shipped model's boxes
    # moving towards the ego's path at 0.1 m/s for a pedestrian stepping out at 1.8 and 0.3
    # for a truck pulling out at 6.4 (seeds 0-29, hit or not), and its tracks reading the
    # crossing late from positions. The same start, data and schedule as drive6, so the
    # weight is the one difference; judged as drive6 was (eight sizes, its profile) by the
    # rule set before its runs. Not shipped (2026-12-25, benchmarks/results/
    # drive5v_eight_selection): selection hazards 3/60, dense urban 33.89 s; on seeds 0-9
    # 2/30 (jaywalker 1, merge 1), dense urban 1.13x fixed 0.25 m; 6/150 in all. Its boxes
    # still read pedestrians and the crossing truck as still (velocity_reading.py).
    "mural_pp_drive5v": Run(PP, ALL, epochs=1, init_from="mural_pp_drive5", lr=0.0005,
                            extra_caches=DRIVE5_CACHES, code_weights=(1.0,) * 10,
                            record=DRIVE5_RECORD),
    # drive5v with the global rotation drawn in [-pi, pi] instead of the config's pi/4: on
    # held-out hazard keyframes (drive_hazards7) the shipped model, drive6 and drive5v read
    # cars moving along the sensor's x at 0.87-0.95 of their speed but the truck pulling out
    # across it at 0.00 (velocity_reading.py), and most moving objects in the training data
    # move along x.
    # A full rotation shows that traffic crossing at every angle. The one difference from
    # drive5v; judged as it was, by the rule set before its runs. Not shipped (2026-12-25,
    # benchmarks/results/drive5r_eight_selection): selection hazards 8/60 (merge 4), dense
    # urban 34.18 s; its boxes still read the truck (0.00) and pedestrians (0.02) as still.
    "mural_pp_drive5r": Run(PP, ALL, epochs=1, init_from="mural_pp_drive5", lr=0.0005,
                            extra_caches=DRIVE5_CACHES, code_weights=(1.0,) * 10,
                            record=DRIVE5_RECORD, rotation=math.pi),
    # drive5v with LeakyReLU (slope 0.1) in the head's attribute branches: velocity_reading.py
    # found the truck task's velocity branch silent (every hidden unit off, the output its
    # bias alone) on 10 of drive6's and drive5v's 18 detections of the crossing truck, so
    # those send the branch no gradient; a leak lets them. The same start (drive5's ReLU
    # weights load unchanged), data and schedule as drive5v. Trained 2026-12-25: no reading
    # of the crossing truck is silent any more (0/18), but it still reads 0.00 of its speed
    # (benchmarks/results/velocity_reading_drive5l.json). Not shipped (2026-12-25,
    # benchmarks/results/drive5l_eight_selection): selection hazards 3/60, dense urban
    # 33.64 s; on seeds 0-9 2/30 (jaywalker 1, truck 1), dense urban 1.09x fixed 0.25 m;
    # 0/60 on seeds 10-29, 5/150 in all.
    "mural_pp_drive5l": Run(PP, ALL, epochs=1, init_from="mural_pp_drive5", lr=0.0005,
                            extra_caches=DRIVE5_CACHES, code_weights=(1.0,) * 10,
                            record=DRIVE5_RECORD, attribute_leak=0.1),
    # drive5v's head trained again with the backbone frozen (train_only): velocity_probe.py
    # found a linear probe on drive6's BEV backbone output reading held-out pedestrians
    # crossing at 0.87 of their speed where its head read 0.04, and the head reading only
    # 0.15 of pedestrians' motion on the frames it trained on: the features hold the motion,
    # the head has not learned to read it. drive5v's data and code weights, from its final
    # weights; twice its peak LR, since only the head moves. Judged by the rule set before
    # its training (eight sizes, drive5v's profile); 40 min here beside another training.
    # Not shipped (2026-12-25, benchmarks/results/drive5h_eight_selection): selection hazards
    # 1/60, dense urban 33.74 s; on seeds 0-9 2/30 (jaywalker 1, truck 1), dense urban 1.09x
    # fixed 0.25 m; 4/150 in all, the fewest yet. Its head reads held-out pedestrians at 0.40
    # at their centres (drive5v 0.25; velocity_probe.py), its boxes at 0.20 along and 0.07
    # across (0.07, 0.01; velocity_reading.py); the truck still at 0.
    "mural_pp_drive5h": Run(PP, ALL, epochs=1, init_from="mural_pp_drive5v", lr=0.001,
                            extra_caches=DRIVE5_CACHES, code_weights=(1.0,) * 10,
                            record=DRIVE5_RECORD, train_only=("head",)),
    # drive5h's recipe for two more epochs from its weights: its one epoch moved the head's
    # reading of pedestrians halfway to the backbone probe's, and left it far under that
    # probe across (0.15 against 1.04). Judged by the rule set before its training. Not
    # shipped (2026-12-25, benchmarks/results/drive5h2_eight_selection): selection hazards
    # 4/60 (merge 4), dense urban 36.44 s; on seeds 0-9 1/30 (truck), dense urban 1.11x fixed
    # 0.25 m; 1/60 (truck) on seeds 10-29, 6/150 in all, none a jaywalker. Its boxes read
    # pedestrians at 0.45 along (drive5h 0.20), the truck still at 0.
    "mural_pp_drive5h2": Run(PP, ALL, epochs=2, init_from="mural_pp_drive5h", lr=0.001,
                             extra_caches=DRIVE5_CACHES, code_weights=(1.0,) * 10,
                             record=DRIVE5_RECORD, train_only=("head",)),
    # drive5h2 with drive5l's leak, its head trained two more epochs: two head-only epochs left
    # the truck unread and its velocity branch silent on 11 of its 16 detections, where the
    # leak (drive5l) ended the silence. Judged by the rule set before its training. Trained
    # 2026-12-25: no reading of the truck silent (0/17), still read at 0.00; pedestrians at
    # 0.57 along (benchmarks/results/velocity_reading_drive5hl.json). Meets the ship bar
    # (2026-12-25, benchmarks/results/drive5hl_eight_selection): selection hazards 4/60; on
    # seeds 0-9 0/30, dense urban 1.07x fixed 0.25 m; 1/60 (truck) on seeds 10-29, 5/150.
    # Shipped as reference/mural_pp_drive (2026-12-25, benchmarks/ship_models.py, with the
    # eight sizes it was judged at).
    "mural_pp_drive5hl": Run(PP, ALL, epochs=2, init_from="mural_pp_drive5h2", lr=0.001,
                             extra_caches=DRIVE5_CACHES, code_weights=(1.0,) * 10,
                             record=DRIVE5_RECORD, train_only=("head",), attribute_leak=0.1),
    # A short PillarNet MURAL run: latency (active-cell counts, stage times) does not depend
    # on how well a model is trained, so the latency benchmark can use it before the full
    # PillarNet runs below exist; its accuracy is not a result.
    "mural_pn_short": Run(PN, ALL, epochs=1),
    # PillarNet: baselines and MURAL; CenterPoint at its finest.
    "pn_0.250": Run(PN, [0.25]),
    "pn_0.320": Run(PN, [0.32]),
    "pn_0.500": Run(PN, [0.5]),
    "mural_pn": Run(PN, ALL),
    "mural_pn_sharedbn": Run(PN, ALL, shared_bn=True),
    "mural_pn_ft": Run(PN, ALL, epochs=2, init_from="pn_0.250"),
    # The same second cycle for PillarNet, shipped as pillarnet_synth. (One epoch of it made
    # every size worse: 0.257 / 0.208 / 0.107 mAP against mural_pn_ft's 0.266 / 0.215 /
    # 0.109; two epochs gave 0.321 / 0.271 / 0.136, 2026-12-15.)
    "mural_pn_ft2": Run(PN, ALL, epochs=2, init_from="mural_pn_ft", lr=0.001),
    "cp_0.250": Run(CP, [0.25]),
    # CenterPoint, multi-resolution by the same fine-tuning recipe (voxel models get no
    # synthesized resolutions: the paper found BN synthesis does not transfer to them).
    "mural_cp_ft": Run(CP, ALL, epochs=2, init_from="cp_0.250"),
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", default=list(RUNS), choices=list(RUNS))
    p.add_argument("--out", default=str(REPO / "runs"), help="folder of run folders (default runs/)")
    args = p.parse_args(argv)
    for name in args.runs:
        run = RUNS[name]
        out = Path(args.out) / name
        if (out / "model.safetensors").exists():
            print(f"{name}: done, skipping", flush=True)
            continue
        resume = (out / "checkpoints" / "latest").exists()
        print(f"{name}: {'resuming' if resume else 'starting'} ({run})", flush=True)
        t0 = time.time()
        if out.exists() and not resume:
            # A run that died before its first checkpoint: nothing to keep.
            shutil.rmtree(out)
        try:
            train_overrides = run.train_overrides(Path(args.out))
        except InitError as err:
            print(f"{name}: error: {err}", file=sys.stderr)
            return 2
        result = run_training(REPO / run.config, out, resume=resume, resolutions_override=run.sizes,
                              shared_bn=run.shared_bn, train_overrides=train_overrides,
                              data_overrides=run.data_overrides(),
                              head_overrides=run.head_overrides(), progress=False)
        print(f"{name}: {result.steps} steps, {(time.time() - t0) / 60:.1f} min this call", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

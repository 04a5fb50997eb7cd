"""The bodies shipped inside the package, by name.

## Bundled bodies

Every body faces +x and rests on the flat start pad (y = 100 px, x 0..280 px). All but `bipedal` have their
lowest point 3..5 px above it, joint anchors that meet at rest and rest angles inside every joint's limits
(no snap on the first step). Box2D measures a hinge's angle from the rest pose, so `LowerAngle`/`UpperAngle`
are offsets from the pose in the file. Key order is action and observation order: the motors are listed here
in that order. Limb pairs: `Left...`/`L` is the far limb (`Depth` 1), `Right...`/`R` the near one (`Depth`
0); far limbs come first in each file, as in `bipedal`. Only feet, legs and (harmless) tails may touch the
ground; a Hull, head, neck, arm or body segment touching it ends the episode.

* `bipedal` -- BipedalWalker-v3's robot, exactly as v3 builds it (including its first-step settling).
  5 parts, 4 motors (BackHip, BackKnee, FrontHip, FrontKnee), 43 observations.
* `humanoid` -- upright torso (the Hull), a round head welded on (not reported), two legs (thigh, shin)
  and two arms (upper arm, forearm). 10 parts, 8 motors: LeftHip, LeftKnee, RightHip, RightKnee,
  LeftShoulder, LeftElbow, RightShoulder, RightElbow (hips/knees 80, shoulders 30, elbows 20).
  71 observations. Knees rest on their hyperextension stop; with zero action it topples over.
* `humanoid-feet` -- the humanoid with a foot on each shin on an actuated ankle (torque 40). 12 parts,
  10 motors: LeftHip, LeftKnee, LeftAnkle, RightHip, RightKnee, RightAnkle, then the four arm motors as in
  `humanoid`. 85 observations.
* `raptor` -- horizontal body (the Hull) with a neck-and-head part and a two-piece tail on passive,
  limited hinges (reported, so the policy can feel them swing; the tail may touch the ground), and two
  strong digitigrade legs: thigh, shin and a foot. 10 parts, 6 motors: LeftHip, LeftKnee, LeftAnkle,
  RightHip, RightKnee, RightAnkle (hips/knees 100, ankles 60). 78 observations. With zero action it sits
  back onto its tail.
* `dog` -- horizontal torso (the Hull) with a welded head and a passive tail (neither reported), four
  legs of thigh and shin. 11 parts, 8 motors: FrontLeftHip, FrontLeftKnee, RearLeftHip, RearLeftKnee,
  FrontRightHip, FrontRightKnee, RearRightHip, RearRightKnee (all 80). 71 observations. It stands with
  zero action: knees rest on their hyperextension stops (a loaded leg is a rigid strut), the rear legs
  stand in stride (a rigid triangle with the ground) and the front legs together (one strut).
* `centipede` -- five body segments in a row joined by passive hinges limited to +-0.35 rad: the middle
  one is the Hull, then Seg1, Seg2 ahead of it and Seg-1, Seg-2 behind; only the Hull and the leg joints
  are reported. Each segment has a pair of crouched legs, thigh and shin, the far one spread backward and
  the near one forward. 25 parts, 20 motors: for Hull, Seg1, Seg2, Seg-1, Seg-2 in turn, LHip, LKnee, RHip,
  RKnee (hips 40, knees 30). 155 observations. It stands with zero action: each knee rests on its flex
  stop, where the load keeps it.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

DATA_DIR = Path(__file__).parent / "data"
DATASETS_DIR = DATA_DIR / "datasets"


def list_bodies() -> list[str]:
    """Names of the bundled bodies, usable wherever a body is expected."""
    return sorted(p.stem for p in DATA_DIR.glob("*.json"))


def bundled_path(name: str) -> Path | None:
    """The file of a bundled body, or None if `name` is not one: a bundled body's name (`dog`), the name of a
    body of a bundled dataset as the tools print it (`bipedal-s11-k1`), or `DATASET:NAME` (needed only when two
    datasets have a body of that name: a ValueError says so)."""
    if "/" in name or "\\" in name:
        return None
    path = DATA_DIR / f"{name}.json"
    if path.is_file():
        return path
    dataset, _, body = name.rpartition(":")
    found = [(d, f) for d, f in _dataset_bodies().get(body, []) if not dataset or d == dataset]
    if len(found) > 1:
        raise ValueError(f"body '{name}' is in the datasets {' and '.join(d for d, _ in found)}: name it as "
                         + " or ".join(f"{d}:{body}" for d, _ in found))
    return found[0][1] if found else None


@lru_cache(maxsize=1)
def _dataset_bodies() -> dict[str, list[tuple[str, Path]]]:
    """Body name -> [(bundled dataset, file)], from the bundled datasets' manifests (a manifest that cannot be
    read adds nothing here; loading that dataset reports it)."""
    out: dict[str, list[tuple[str, Path]]] = {}
    for manifest in sorted(DATASETS_DIR.glob("*/manifest.json")):
        try:
            records = json.loads(manifest.read_text(encoding="utf-8"))["bodies"]
            for r in records:
                file = (manifest.parent / r["file"]).resolve()
                if file.is_relative_to(manifest.parent.resolve()) and file.is_file():
                    out.setdefault(str(r["name"]), []).append((manifest.parent.name, file))
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return out

"""Write the rig section of docs/model-card.md: the shipped model on every rig of docs/rigs.md.

The records come from `python scripts/rig_transfer.py` (docs/rigs.json, "transfer", the rows of
`runtime/default_model`), so the section is what was measured, never a hand edit; it refuses records
measured on other graphs than the shipped ones (their `model_files` against the manifest's `files`).
The section goes before the INT8 one (scripts/model_card_int8.py rewrites only from its own heading on)
and replaces an earlier rig section. Torch-free.

    python scripts/rig_transfer.py && python scripts/model_card_rigs.py
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import rig_common as rc

HEADING = "## Other rigs"
INT8_HEADING = "## The INT8 model"
MODEL = "runtime/default_model"
BEFORE = "v2 (before rig augmentation)"  # docs/rigs.json's label of the model this one replaced


def render(rows: list[dict], before: dict[str, dict]) -> str:
    classes = rc.CLASSES
    base = next(r["iou"] for r in rows if r["rig"] == rc.BASELINE)
    lines = ["| rig | cameras | " + " | ".join(rc.SHORT[c] for c in classes) + " | d vehicle | d drivable |"
             + (" vehicle before | drivable before |" if before else ""),
             "|" + "---|" * (4 + len(classes) + (2 if before else 0))]
    for r in rows:
        cells = [rc._fmt(r["iou"][c]) for c in classes]
        cells += [rc._delta(r["iou"]["vehicle"], base["vehicle"]),
                  rc._delta(r["iou"]["drivable_area"], base["drivable_area"])]
        if before:
            b = before.get(r["rig"], {})
            cells += [rc._fmt(b.get("vehicle")), rc._fmt(b.get("drivable_area"))]
        lines.append(f"| {r['rig']} | {r['cameras']} | " + " | ".join(cells) + " |")
    machine = ", ".join(sorted({r["machine"] for r in rows}))
    return f"""{HEADING}

The model on every rig of docs/rigs.md: the presets of `gbev synth --list-rigs`, nuscenes6 re-mounted
(every camera moved up to +-10 cm and turned up to +-3 deg, three seeds) and the probe rigs of docs/rigs/
(nuscenes6's cameras on other sensors), each rendering the same held-out world (seed {rows[0]['seed']},
{rows[0]['frames']} frames), all objects, threshold 0.5, the runtime path (`python scripts/rig_transfer.py
--probes`; {machine}), whose crop keeps every camera's principal point on the training rig's row
(`input.principal_row`). "d" is the change against nuscenes6 on the same frames; "before" is the model
this one replaced (v2 without its third, rig-augmented stage), measured with the bottom-rows crop it
shipped with. 24 frames are few: read differences under ~1.5 points as noise. Where the losses come from,
and what no model can recover (front5 sees 89 % of the grid), is in docs/rigs.md.

{chr(10).join(lines)}
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--card", type=Path, default=rc.REPO / "docs" / "model-card.md")
    ap.add_argument("--model", type=Path, default=rc.REPO / MODEL)
    args = ap.parse_args()
    records = rc.load_records().get("transfer", [])
    rows = [r for r in records if r.get("model") == MODEL]
    files = rc.model_files(args.model)
    stale = [r["rig"] for r in rows if r.get("model_files") != files]
    if not rows or stale:
        sys.exit(f"{rc.RECORDS}: no transfer records of {args.model}'s graphs"
                 + (f" (rigs {', '.join(stale)} were measured on other files)" if stale else "")
                 + "; run python scripts/rig_transfer.py first")
    before = {r["rig"]: r["iou"] for r in records if r.get("model") == BEFORE}
    section = render(rows, before)
    text = args.card.read_text()
    if HEADING in text:  # replace the earlier section, up to the next heading
        head, rest = text.split(HEADING, 1)
        tail = rest[rest.find("\n## "):] if "\n## " in rest else ""
        text = head.rstrip("\n") + "\n\n" + section + tail
    elif INT8_HEADING in text:
        head, rest = text.split(INT8_HEADING, 1)
        text = head.rstrip("\n") + "\n\n" + section + "\n" + INT8_HEADING + rest
    else:
        text = text.rstrip("\n") + "\n\n" + section
    args.card.write_text(text)
    print(f"{args.card}: rig section written ({len(rows)} rigs)")


if __name__ == "__main__":
    main()

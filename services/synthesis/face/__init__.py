"""The face workflow: regions, one exemplar each, merged 16K maps and the report (SPEC 6, 8).

``synthesize_face`` (``driver``) runs the three steps a queue runs on many machines:

1. ``plan_face`` (``plan``): checks the inputs (``validate_inputs``, ``inputs``), splits the
   region mask into connected components, prepares each exemplar once
   (``exemplar.prepare_exemplar``), solves every component's coarse levels
   (``tiles.solve_coarse``) and lists the work items (component x output tile). Everything
   goes into a work folder.
2. ``run_face_tile`` (``tile``): one work item, from the work folder; idempotent (a finished
   item is skipped), so a lost worker costs one tile.
3. ``finish_face`` (``finish``): streams the tiles into the output maps one output tile at a
   time (``compose``): the scan's low band plus each region's synthesized band, feathered by
   weights from a distance transform of the mask; outside the regions the scan upsampled
   (bicubic); the specular albedo borrowed from the exemplars through the source map; normals
   from the displacement; previews; ``report.json`` (``report``). Outputs are written in a
   temporary folder renamed at the end.

Region labels (SPEC section 3): 1 forehead, 2 temples, 3 nose, 4 cheeks, 5 chin, 6 upper
eyelids (from the forehead exemplar unless one is given).
"""

from services.synthesis.face.driver import synthesize_face
from services.synthesis.face.finish import finish_face
from services.synthesis.face.inputs import (
    EXEMPLAR_PITCH_RANGE_UM,
    SCAN_PITCH_RANGE_UM,
    ExemplarSource,
    FaceInputs,
    resolve_exemplar,
    validate_inputs,
)
from services.synthesis.face.plan import item_path, load_plan, plan_face, write_plan
from services.synthesis.face.tile import run_face_tile

__all__ = [
    "EXEMPLAR_PITCH_RANGE_UM",
    "SCAN_PITCH_RANGE_UM",
    "ExemplarSource",
    "FaceInputs",
    "finish_face",
    "item_path",
    "load_plan",
    "plan_face",
    "resolve_exemplar",
    "run_face_tile",
    "synthesize_face",
    "validate_inputs",
    "write_plan",
]

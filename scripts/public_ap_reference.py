"""Run the authors' released AP evaluation (haomo-ai/SuperFusion, ``evaluate_json_split.py``)
on a nuScenes-format dataroot and a predictions.json, and write its per-frame and per-cell
values as a reference fixture for ``superfusion-public`` (tests/test_public_ap.py).

Their code is GPL-3.0 and is NOT part of this project: pass a checkout of it (a work tree,
or a bare git directory such as the one ``git clone --bare`` writes) with ``--theirs``;
it is run unmodified from a temporary copy. What their imports need and this machine
lacks is stood in for by small modules this script writes into a temporary folder (never
into the repository or their checkout):

- ``nuscenes`` (the devkit): the tables, the map expansion and its patch queries
  (``_get_layer_line`` / ``_get_layer_polygon``: intersect with the rotated patch in the
  global frame, rotate by -yaw about the ego, translate to the ego), ``create_splits_scenes``
  (every split lists every scene of the dataroot: simulated scene names are in no
  official list), ``quaternion_yaw``; ``pyquaternion.Quaternion`` (rotation matrix);
- their training-only modules (``model_front``, ``data.lidar``, ``data.image``,
  ``data.utils``: compiled scatter ops, torchvision) and PIL, never called by the evaluation;
- the map locations: their code loads exactly the four nuScenes maps, so a location of the
  dataroot is served under its own name when it is one of the four (the simulator uses
  those names) and an absent one is an empty map;
- CUDA: ``Tensor.cuda`` returns the tensor;
- shapely 2: ring coordinates were mutable and multi-part geometries iterable in shapely 1;
  their code relies on both (reversing a ring's orientation in place, iterating a
  MultiLineString), so rings handed out by ``Polygon.exterior`` / ``interiors`` accept a
  new ``coords`` and multi-part geometries iterate over their parts.

Per frame and per interval, the increments their ``instance_mask_AP`` adds to its AP sums
and frame counts are recorded (batch size 1), next to their final matrices.

    python scripts/public_ap_reference.py --theirs /path/to/SuperFusion --dataroot D \\
        --pred O/predictions.json --out tests/fixtures/public_ap_reference.json --name W \\
        --world '{"seed": S, "scenes": 1, "samples": 5, "sweeps": 2}'

The fixture's two worlds were made so (``superfusion simulate`` then ``predict``):

    superfusion simulate --dataroot D --scenes 1 --samples 5 --seed S --sweeps 2 --no-true-depth
    superfusion predict --dataroot D --model models/superfusion-long.onnx --out O --backend ort

with S = 11 ("no_gt_frames": frames with predicted crossings and no GT crossing) and S = 12
("ring_behind": a boundary ring that closes behind the car). Their run takes about 10 s
a frame on a CPU.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

SHIMS = {
    "pyquaternion.py": '''
        import numpy as np

        class Quaternion:
            def __init__(self, q):
                self.q = np.asarray(q, dtype=float).reshape(4)

            @property
            def rotation_matrix(self):
                q = self.q
                if abs(1.0 - float(np.dot(q, q))) >= 1e-14:
                    n = float(np.sqrt(np.dot(q, q)))
                    if n > 0:
                        q = q / n
                w, x, y, z = q
                a = np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])
                b = np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])
                return np.dot(a, b.conj().transpose())[1:][:, 1:]
    ''',
    "nuscenes/__init__.py": '''
        import json, os

        class NuScenes:
            def __init__(self, version="v1.0-mini", dataroot="", verbose=False):
                self.version, self.dataroot = version, dataroot
                self._t = {}
                for name in ("sample", "sample_data", "ego_pose", "scene", "log", "calibrated_sensor", "sensor"):
                    with open(os.path.join(dataroot, version, name + ".json")) as f:
                        self._t[name] = {r["token"]: r for r in json.load(f)}
                self.sample = list(self._t["sample"].values())
                # the devkit's reverse index: sample["data"][channel] = key-frame sample_data token
                chan = {c["token"]: self._t["sensor"][c["sensor_token"]]["channel"]
                        for c in self._t["calibrated_sensor"].values()}
                for s in self.sample:
                    s["data"] = {}
                for sd in self._t["sample_data"].values():
                    if sd.get("is_key_frame"):
                        self._t["sample"][sd["sample_token"]]["data"][chan[sd["calibrated_sensor_token"]]] = sd["token"]
                self.scene = list(self._t["scene"].values())

            def get(self, table, token):
                return self._t[table][token]
    ''',
    "nuscenes/utils/__init__.py": "",
    "nuscenes/utils/splits.py": '''
        import json, os

        def create_splits_scenes(verbose=False):
            root, version = os.environ["SF_REF_DATAROOT"], os.environ["SF_REF_VERSION"]
            with open(os.path.join(root, version, "scene.json")) as f:
                names = [s["name"] for s in json.load(f)]
            return {k: list(names) for k in ("train", "val", "test", "mini_train", "mini_val")}
    ''',
    "nuscenes/eval/__init__.py": "",
    "nuscenes/eval/common/__init__.py": "",
    "nuscenes/eval/common/utils.py": '''
        import numpy as np
        from pyquaternion import Quaternion

        def quaternion_yaw(q):
            v = np.dot(q.rotation_matrix, np.array([1, 0, 0]))
            return np.arctan2(v[1], v[0])
    ''',
    "nuscenes/map_expansion/__init__.py": "",
    "nuscenes/map_expansion/map_api.py": '''
        import json, os
        from shapely import affinity
        from shapely.geometry import LineString, MultiPolygon, Polygon, box

        class NuScenesMap:
            def __init__(self, dataroot="", map_name="singapore-onenorth"):
                path = os.path.join(dataroot, "maps", "expansion", map_name + ".json")
                data = {}
                if os.path.isfile(path):
                    with open(path) as f:
                        data = json.load(f)
                self._tables = {}
                for name in ("node", "line", "polygon", "road_divider", "lane_divider", "ped_crossing",
                             "road_segment", "lane"):
                    recs = data.get(name, [])
                    setattr(self, name, recs)
                    self._tables[name] = {r["token"]: r for r in recs}

            def get(self, table, token):
                return self._tables[table][token]

            def extract_line(self, line_token):
                rec = self.get("line", line_token)
                return LineString([(self.get("node", t)["x"], self.get("node", t)["y"]) for t in rec["node_tokens"]])

            def extract_polygon(self, polygon_token):
                rec = self.get("polygon", polygon_token)
                ext = [(self.get("node", t)["x"], self.get("node", t)["y"]) for t in rec["exterior_node_tokens"]]
                holes = [[(self.get("node", t)["x"], self.get("node", t)["y"]) for t in h["node_tokens"]]
                         for h in rec.get("holes", [])]
                return Polygon(ext, holes)

        class NuScenesMapExplorer:
            def __init__(self, map_api):
                self.map_api = map_api

            def extract_polygon(self, polygon_token):
                return self.map_api.extract_polygon(polygon_token)

            @staticmethod
            def get_patch_coord(patch_box, patch_angle=0.0):
                x, y, h, w = patch_box
                patch = box(x - w / 2.0, y - h / 2.0, x + w / 2.0, y + h / 2.0)
                return affinity.rotate(patch, patch_angle, origin=(x, y), use_radians=False)

            def _to_local(self, geom, patch_box, patch_angle):
                x, y = patch_box[0], patch_box[1]
                geom = affinity.rotate(geom, -patch_angle, origin=(x, y), use_radians=False)
                return affinity.affine_transform(geom, [1.0, 0.0, 0.0, 1.0, -x, -y])

            def _get_layer_line(self, patch_box, patch_angle, layer_name):
                patch = self.get_patch_coord(patch_box, patch_angle)
                out = []
                for rec in getattr(self.map_api, layer_name):
                    line = self.map_api.extract_line(rec["line_token"])
                    if line.is_empty:
                        continue
                    new = line.intersection(patch)
                    if not new.is_empty:
                        out.append(self._to_local(new, patch_box, patch_angle))
                return out

            def _get_layer_polygon(self, patch_box, patch_angle, layer_name):
                patch = self.get_patch_coord(patch_box, patch_angle)
                out = []
                for rec in getattr(self.map_api, layer_name):
                    poly = self.map_api.extract_polygon(rec["polygon_token"])
                    if poly.is_valid:
                        new = poly.intersection(patch)
                        if not new.is_empty:
                            new = self._to_local(new, patch_box, patch_angle)
                            if new.geom_type == "Polygon":
                                new = MultiPolygon([new])
                            out.append(new)
                return out
    ''',
}

RUNNER = '''
import json, sys, types
import numpy as np
import torch

torch.Tensor.cuda = lambda self, *a, **k: self

# shapely 1 behaviour their code relies on (see the script's docstring)
import shapely.geometry as sg
from shapely.geometry.base import BaseMultipartGeometry

class _Ring:
    def __init__(self, ring):
        object.__setattr__(self, "_ring", ring)
    def __getattr__(self, name):
        return getattr(self._ring, name)
    def __setattr__(self, name, value):
        if name != "coords":
            raise AttributeError(name)
        object.__setattr__(self, "_ring", sg.LinearRing(value))

_ext, _int = sg.Polygon.exterior, sg.Polygon.interiors
sg.Polygon.exterior = property(lambda self: _Ring(_ext.fget(self)))
sg.Polygon.interiors = property(lambda self: [_Ring(r) for r in _int.fget(self)])
BaseMultipartGeometry.__iter__ = lambda self: iter(self.geoms)

# training-only modules of theirs, never called by the evaluation
for name in ("model_front", "model_front.voxel", "data.lidar", "data.image", "data.utils", "PIL", "PIL.Image"):
    m = types.ModuleType(name)
    m.__path__ = []
    sys.modules[name] = m
sys.modules["model_front.voxel"].pad_or_trim_to_np = None
sys.modules["data.lidar"].get_lidar_data = None
sys.modules["data.image"].normalize_img = sys.modules["data.image"].img_transform = None
sys.modules["data.utils"].label_onehot_encoding = None
sys.modules["PIL"].Image = sys.modules["PIL.Image"]

import evaluate_json_split as ej

frames = []
_orig = ej.instance_mask_AP

def recording(AP_matrix, AP_count_matrix, *args, **kw):
    before, cbefore = AP_matrix.clone(), AP_count_matrix.clone()
    _orig(AP_matrix, AP_count_matrix, *args, **kw)
    frames.append({"ap": (AP_matrix - before).tolist(), "count": (AP_count_matrix - cbefore)[:, 0].tolist()})

ej.instance_mask_AP = recording
args = types.SimpleNamespace(version=sys.argv[3], dataroot=sys.argv[1], eval_set="val", result_path=sys.argv[2],
                             bsz=1, thickness=5, max_channel=3, CD_threshold=5, xbound=[-90.0, 90.0, 0.15],
                             ybound=[-15.0, 15.0, 0.15], bidirectional=False, threshold_iou=0.1)
res = ej.get_val_info(args)
ds = ej.HDMapNetEvalDataset(args.version, args.dataroot, args.eval_set, args.result_path,
                            {"xbound": args.xbound, "ybound": args.ybound, "thickness": 5})
tokens = [s["token"] for s in ds.samples]
names = ("0-30", "30-60", "60-90")
per_frame = {}
for k, tok in enumerate(tokens):
    per_frame[tok] = {names[j]: frames[3 * k + j] for j in range(3)}
out = {"tokens": tokens, "per_frame": per_frame,
       "ap": {names[0]: res["Average_precision_0_30"].tolist(), names[1]: res["Average_precision_30_60"].tolist(),
              names[2]: res["Average_precision_60_90"].tolist(), "all": res["AP"].tolist()}}
with open(sys.argv[4], "w") as f:
    json.dump(out, f)
'''


def _theirs_tree(theirs: Path, tmp: Path) -> Path:
    """A work tree of their code: ``theirs`` itself, or the Python files of HEAD of a bare
    git directory (a mirror may lack its large pictures)."""
    if (theirs / "evaluate_json_split.py").is_file():
        return theirs
    dest = tmp / "theirs"
    dest.mkdir()
    archive = subprocess.run(["git", "--git-dir", str(theirs), "archive", "HEAD", "--", "*.py"], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return dest


def run_reference(theirs: Path, dataroot: Path, pred: Path, version: str = "v1.0-mini",
                  python: str = sys.executable) -> dict:
    """Their evaluation's output on (dataroot, pred): {"tokens", "per_frame", "ap"}."""
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        tree = _theirs_tree(theirs, tmp)
        shims = tmp / "shims"
        for rel, text in SHIMS.items():
            path = shims / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(textwrap.dedent(text))
        runner = tmp / "run_theirs.py"
        runner.write_text(RUNNER)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(shims), str(tree)]),
                   SF_REF_DATAROOT=str(dataroot), SF_REF_VERSION=version)
        out = tmp / "out.json"
        subprocess.run([python, str(runner), str(dataroot), str(pred.resolve()), version, str(out)],
                       cwd=tree, env=env, check=True)
        return json.loads(out.read_text())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--theirs", required=True, type=Path, help="checkout of haomo-ai/SuperFusion (work tree or git dir)")
    p.add_argument("--dataroot", required=True, type=Path)
    p.add_argument("--pred", required=True, type=Path, help="predictions.json (submission layout)")
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--out", required=True, type=Path, help="fixture JSON to write (other worlds in it are kept)")
    p.add_argument("--name", required=True, help="the world's key in the fixture")
    p.add_argument("--python", default=sys.executable, help="a Python with torch, numpy, shapely, opencv, tqdm")
    p.add_argument("--world", default="{}",
                   help="JSON object stored as the world's 'simulate' arguments (how the test rebuilds it)")
    args = p.parse_args(argv)
    ref = run_reference(args.theirs, args.dataroot, args.pred, args.version, args.python)
    pred = json.loads(args.pred.read_text())
    fixture = json.loads(args.out.read_text()) if args.out.is_file() else {}
    fixture.setdefault("source", "haomo-ai/SuperFusion 6141af0 evaluate_json_split.py, run by scripts/public_ap_reference.py")
    fixture.setdefault("worlds", {})[args.name] = {
        "simulate": json.loads(args.world), "version": args.version,
        "predictions": {"meta": {"vector": True}, "results": pred["results"]}, **ref}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(fixture, separators=(",", ":")) + "\n")
    print(f"wrote {args.name} into {args.out} ({args.out.stat().st_size} bytes, {len(ref['tokens'])} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

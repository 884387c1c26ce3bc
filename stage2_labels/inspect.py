"""``neurocs-pipeline inspect FILE.h5``: summary of a label file and one instance (or frame) as an open3d
point cloud.

Points are the stored NOCS times the box size ``x_obj = o * [l, h, w]`` of the pixels whose rendered
occupancy > 0.5 and that are inside the GT mask; in the object frame (``--frame-coords object``) or placed
in the camera frame with the box (``camera``: ``X = R_y(ry) x_obj + centre``). Colours: the NOCS colour
``o + 0.5`` or the rendered RGB (divided by the occupancy, i.e. the surface colour). Written as
``<out>/<stem>_<what>.ply`` plus the 3D box as a LineSet ``<out>/<stem>_<what>_box.ply``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

from neurocs import geometry as geo
from neurocs.data import labels_h5
from neurocs.run.cache import verify_artifact_file
from neurocs.run.paths import UserPath, claim_outputs

__all__ = ["InstanceCloud", "instance_cloud", "box_lineset_arrays", "label_file_summary", "inspect_cmd",
           "BOX_EDGES"]

# edges of geometry.box_corners_obj's corner order (bottom 0-3, top 4-7)
BOX_EDGES = np.array([(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)])


@dataclass
class InstanceCloud:
    points: np.ndarray      # [K, 3] metres, object or camera frame
    colours: np.ndarray     # [K, 3] in [0, 1]
    corners: np.ndarray     # [8, 3] the 3D box in the same frame
    pixels: np.ndarray      # [K, 2] map pixel (row, column) of each point


def instance_cloud(inst: labels_h5.LabelInstance, colour: str = "nocs", frame_coords: str = "object",
                   occ_threshold: float = 0.5) -> InstanceCloud:
    """Point cloud of one stored instance over pixels with occupancy > occ_threshold inside the GT mask."""
    if colour not in ("nocs", "rgb") or frame_coords not in ("object", "camera"):
        raise ValueError(f"colour must be nocs|rgb and frame_coords object|camera, got {colour!r}, {frame_coords!r}")
    dims, loc, ry = inst.box[:3], inst.box[3:6], float(inst.box[6])
    sel = (inst.occupancy > occ_threshold) & inst.mask
    pix = np.argwhere(sel)                                                # [K, 2] row-major
    o = inst.nocs[sel].astype(np.float64)                                 # [K, 3]
    x = geo.nocs_to_obj(o, dims)                                          # [K, 3] object frame
    corners = geo.box_corners_obj(dims)                                   # [8, 3]
    if frame_coords == "camera":
        c = geo.bottom_center_to_center(loc, dims)
        x = geo.obj_to_cam(x, c, ry)
        corners = geo.obj_to_cam(corners, c, ry)
    if colour == "nocs":
        col = np.clip(o + 0.5, 0.0, 1.0)
    else:
        m = np.maximum(inst.occupancy[sel], 1e-3)[:, None]
        col = np.clip(inst.rgb[sel].astype(np.float64) / 255.0 / m, 0.0, 1.0)
    return InstanceCloud(x, col, corners, pix)


def box_lineset_arrays(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(points [8, 3], lines [12, 2]) of a box LineSet."""
    return np.asarray(corners, np.float64), BOX_EDGES.copy()


def label_file_summary(f) -> str:
    """Schema version, split, counts, stage-1 key and map size of an open label file."""
    idx = labels_h5.read_index(f)
    a = f.attrs
    n = len(idx["row"])
    diff = np.bincount(idx["difficulty"].astype(np.int64) + 1, minlength=4) if n else np.zeros(4, int)
    occ = f["occupancy"]
    lines = [
        f"file            {f.filename}",
        f"schema version  {int(a['schema_version'])}",
        f"split           {a.get('split')}" + (f" (ImageSets {a['imageset']})" if "imageset" in a else ""),
        f"instances       {n} in {len(set(idx['frame_id'].tolist()))} frames "
        f"(easy {diff[1]}, moderate {diff[2]}, hard {diff[3]}, none {diff[0]}); done {int(idx['done'].sum())}; "
        f"complete {bool(a.get('complete', False))}",
        f"stage-1 key     {a.get('stage1_key')}",
        f"map size        {int(a['map_size'])} x {int(a['map_size'])} ({occ.dtype} occupancy, {f['nocs'].dtype} NOCS)",
    ]
    return "\n".join(lines)


def _write_cloud(path: Path, cloud_pts, cloud_col) -> None:
    import open3d as o3d
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(cloud_pts, np.float64)))
    pc.colors = o3d.utility.Vector3dVector(np.asarray(cloud_col, np.float64))
    if not o3d.io.write_point_cloud(str(path), pc, write_ascii=False):
        raise OSError(f"open3d could not write {path}")


def _write_boxes(path: Path, corner_sets) -> None:
    import open3d as o3d
    pts, lines = [], []
    for k, c in enumerate(corner_sets):
        p, e = box_lineset_arrays(c)
        pts.append(p)
        lines.append(e + 8 * k)
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(np.concatenate(pts)),
                              o3d.utility.Vector2iVector(np.concatenate(lines).astype(np.int32)))
    ls.colors = o3d.utility.Vector3dVector(np.tile([[0.1, 0.8, 0.2]], (len(ls.lines), 1)))
    if not o3d.io.write_line_set(str(path), ls):
        raise OSError(f"open3d could not write {path}")


@click.command("inspect")
@click.argument("file", type=UserPath(dir_okay=False))
@click.option("--instance", "instance", type=int, default=None, help="instance index in the file (default 0)")
@click.option("--frame", "frame_id", default=None, help="all instances of this frame id (e.g. 000012)")
@click.option("--out", "out_dir", type=UserPath(file_okay=False), default=None,
              help="folder for the PLY files (default: beside FILE); existing files are not replaced without --force")
@click.option("--force", is_flag=True, help="replace PLY files of the same names in --out")
@click.option("--colour", type=click.Choice(["nocs", "rgb"]), default="nocs", show_default=True)
@click.option("--frame-coords", type=click.Choice(["object", "camera"]), default=None,
              help="object frame (default for --instance) or camera frame with the box (default for --frame)")
@click.option("--show", is_flag=True, help="open an open3d window (needs a display)")
@click.option("--allow-incomplete", is_flag=True, help="also read a label file that is not complete")
def inspect_cmd(file, instance, frame_id, out_dir, colour, frame_coords, show, allow_incomplete, force):
    """Summarize a stage-2 label file and write one instance (or frame) as an open3d PLY point cloud."""
    if instance is not None and frame_id is not None:
        raise click.UsageError("give --instance or --frame, not both")
    if Path(file).is_file():
        verify_artifact_file(file)      # a file of a published artifact: as its manifest records it
    try:
        f = labels_h5.open_label_file(file, require_complete=not allow_incomplete)
    except labels_h5.LabelFileError as e:
        raise click.ClickException(str(e)) from None
    with f:
        click.echo(label_file_summary(f))
        idx = labels_h5.read_index(f)
        n = len(idx["row"])
        if frame_id is not None:
            sel = np.flatnonzero(idx["frame_id"] == frame_id).tolist()
            if not sel:
                raise click.ClickException(f"{file}: no instance of frame {frame_id}")
            what, coords = f"frame{frame_id}", frame_coords or "camera"
        else:
            i = 0 if instance is None else instance
            if not 0 <= i < n:
                raise click.ClickException(f"{file}: instance {i} out of range (file holds {n})")
            sel, what, coords = [i], f"inst{i}", frame_coords or "object"
        if coords == "object" and len(sel) > 1:
            click.echo("note: object-frame clouds of several instances overlap (use --frame-coords camera)")
        clouds = []
        for i in sel:
            if not idx["done"][i]:
                raise click.ClickException(f"{file}: instance {i} has not been rendered yet")
            inst = labels_h5.read_instance(f, i)
            c = instance_cloud(inst, colour, coords)
            clouds.append(c)
            click.echo(f"instance {i}: frame {inst.frame_id} row {inst.row}, box h w l {np.round(inst.box[:3], 2).tolist()} "
                       f"at {np.round(inst.box[3:6], 2).tolist()}, ry {inst.box[6]:.2f}; {len(c.points)} points "
                       f"(occupancy > 0.5 inside the mask of {int(inst.mask.sum())} px)")
    out = Path(out_dir) if out_dir else Path(file).resolve().parent
    stem = Path(file).stem
    ply, box = claim_outputs([out / f"{stem}_{what}.ply", out / f"{stem}_{what}_box.ply"], force, what="--out file")
    out.mkdir(parents=True, exist_ok=True)
    pts = np.concatenate([c.points for c in clouds]) if clouds else np.zeros((0, 3))
    col = np.concatenate([c.colours for c in clouds]) if clouds else np.zeros((0, 3))
    _write_cloud(ply, pts, col)
    _write_boxes(box, [c.corners for c in clouds])
    click.echo(f"point cloud ({coords} frame, {colour} colours): {ply}\nbox: {box}")
    if show:
        if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
            click.echo("no display (DISPLAY is not set): not opening a window; open the PLY files in a viewer")
            return
        import open3d as o3d
        geoms = [o3d.io.read_point_cloud(str(ply)), o3d.io.read_line_set(str(box))]
        o3d.visualization.draw_geometries(geoms, window_name=f"{stem} {what}")

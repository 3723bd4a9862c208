"""Query export for a labelling tool: per scan a JSON of the open queries and a PLY."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pcal.datasets.unified import UnifiedDataset
from pcal.fileio import atomic_path, atomic_write_text
from pcal.select.store import LabelStore

QUERIED_RGB = (1.0, 0.1, 0.1)
OTHER_RGB = (0.6, 0.6, 0.6)


def export_queries(dataset: UnifiedDataset, store: LabelStore, out: Path,
                   on_scan: Callable[[], None] | None = None) -> int:
    """Write ``out/SS/NNNNNN.json`` and ``.ply`` for every scan with open queries.

    The JSON holds ``scan``, ``voxel_size`` and ``queries``: objects with ``round``,
    ``voxel_key`` [i, j, k], ``bounds`` [[x, y, z] min, max] in metres, ``point_indices`` and
    ``num_points``. The PLY is the scan with the queried points red, the rest grey. Returns the
    number of scans written; writes nothing where a record of the store is spoiled.
    """
    import open3d as o3d  # heavy: loaded on first use

    store.check(dataset)
    scan_ids = dataset.scan_ids(store.split)
    for scan_id in scan_ids:  # a spoiled record stops the export before it writes a file
        store.load_scan(scan_id, dataset.load(scan_id, with_labels=False).num_points)
    written = 0
    for scan_id in scan_ids:
        scan = dataset.load(scan_id, with_labels=False)
        queries = store.open_query_points(scan)
        if len(queries):
            lo, hi = queries.bounds()
            rows = []
            for q, row in enumerate(queries.rows):
                points = queries.points(q)
                rows.append({"round": int(row[0]), "voxel_key": row[1:4].tolist(),
                             "bounds": [lo[q].tolist(), hi[q].tolist()],
                             "point_indices": points.tolist(), "num_points": len(points)})
            doc = {"scan": scan_id, "voxel_size": store.voxel_size, "queries": rows}
            atomic_write_text(out / f"{scan_id}.json", json.dumps(doc, indent=1))
            colors = np.tile(np.array(OTHER_RGB), (scan.num_points, 1))
            colors[queries.mask] = QUERIED_RGB
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
                np.asarray(scan.points[:, :3], dtype=np.float64)))
            cloud.colors = o3d.utility.Vector3dVector(colors)
            with atomic_path(out / f"{scan_id}.ply") as tmp:
                o3d.io.write_point_cloud(str(tmp), cloud)
            written += 1
        if on_scan is not None:
            on_scan()
    return written

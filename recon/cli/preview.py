"""Off-screen preview renders of reconstructed meshes (pyvista)."""

from __future__ import annotations

import os

import numpy as np

from recon.core.camera import Intrinsics
from recon.core.mesh import GridMesh


def render_preview(
    mesh: GridMesh,
    *,
    intrinsics: Intrinsics | None = None,
    size: tuple[int, int] = (800, 600),
    azimuth_deg: float = 15.0,
    elevation_deg: float = 10.0,
) -> np.ndarray:
    """(height, width, 3) uint8 render of ``mesh`` with its vertex colours, seen from beside the camera.

    The view direction is the input camera's (towards the mesh's median
    point) turned by ``azimuth_deg``/``elevation_deg`` so the relief shows,
    with the input's vertical field of view when ``intrinsics`` is given; the
    whole mesh is fitted into the frame.
    """
    import pyvista as pv
    from vtkmodules.vtkCommonCore import vtkLogger

    # Headless, VTK warns that it has no X display before it renders off screen anyway.
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    vertices = mesh.vertices if mesh.frame == "opengl" else mesh.vertices * np.array([1.0, -1.0, -1.0])
    faces = np.hstack([np.full((len(mesh.faces), 1), 3), mesh.faces]).ravel()
    surface = pv.PolyData(vertices, faces)
    plotter = pv.Plotter(off_screen=True, window_size=size)
    plotter.set_background("white")
    if mesh.colors is not None:
        surface.point_data["rgb"] = mesh.colors
        plotter.add_mesh(surface, scalars="rgb", rgb=True, smooth_shading=True)
    else:
        plotter.add_mesh(surface, color="lightgrey", smooth_shading=True)
    centre = np.median(vertices, axis=0)
    plotter.camera.position = (0.0, 0.0, 0.0)
    plotter.camera.focal_point = tuple(centre)
    plotter.camera.up = (0.0, 1.0, 0.0)
    if intrinsics is not None:
        plotter.camera.view_angle = intrinsics.fov_y_deg
    plotter.camera.azimuth = azimuth_deg
    plotter.camera.elevation = elevation_deg
    plotter.reset_camera()  # keep the direction, fit the whole mesh in view
    plotter.camera.zoom(1.15)
    image = plotter.screenshot(return_img=True)
    plotter.close()
    return np.asarray(image)[..., :3].astype(np.uint8)


def save_preview(mesh: GridMesh, path: "str | os.PathLike[str]", **options) -> None:
    """Render with :func:`render_preview` and write a PNG atomically."""
    from recon.io.atomic import write_png_atomic

    write_png_atomic(path, render_preview(mesh, **options))

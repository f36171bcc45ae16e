"""Off-screen rendering of surfaces with pyvista, for the reports and the gallery.

:func:`offscreen_plotter` sets pyvista off screen and, on Linux without an X
display, picks VTK's EGL render window (when libEGL is installed) before the
first window is made: VTK would otherwise try X first and print "bad X
server connection" before falling back.  A render that fails, or that
produces a blank image, raises :class:`RenderError`: a report or an example
never silently lacks a figure.
"""

from __future__ import annotations

import ctypes.util
import os
import sys

import numpy as np

from ..errors import HKSmoothError

__all__ = ["RenderError", "prepare_offscreen", "offscreen_plotter", "check_rendered", "surface_views",
           "render_scene", "render_surface", "polydata"]


class RenderError(HKSmoothError):
    """Off-screen rendering failed or produced an empty image."""


def prepare_offscreen() -> None:
    """Environment for off-screen VTK rendering (idempotent; the user's own settings win)."""
    os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY") and ctypes.util.find_library("EGL"):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")


def offscreen_plotter(**kwargs):
    """``pyvista.Plotter(off_screen=True, **kwargs)`` after :func:`prepare_offscreen`."""
    prepare_offscreen()
    try:
        import pyvista as pv

        pv.OFF_SCREEN = True
        return pv.Plotter(off_screen=True, **kwargs)
    except Exception as exc:  # no OpenGL context, broken VTK build
        raise RenderError(
            f"off-screen rendering is not possible here ({type(exc).__name__}: {exc}); install an OpenGL "
            "stack (Debian: apt-get install libegl1 libgl1-mesa-dri)"
        ) from exc


def check_rendered(image, what: str = "the rendering") -> np.ndarray:
    """``image`` (h, w, 3 or 4) unless it is a single colour (a failed render)."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[0] < 2 or img.shape[1] < 2:
        raise RenderError(f"{what}: no image came back (shape {img.shape})")
    if np.all(img == img[:1, :1]):
        raise RenderError(f"{what} is blank (one colour): the scene was not drawn")
    return img


def polydata(vertices, faces):
    """A ``pyvista.PolyData`` of a triangle mesh."""
    import pyvista as pv

    faces = np.asarray(faces, dtype=np.int64)
    cells = np.column_stack([np.full(len(faces), 3, dtype=np.int64), faces]).ravel()
    return pv.PolyData(np.asarray(vertices, dtype=float), cells)


def surface_views(vertices, hemisphere=None):
    """Two opposite views of a surface: ``[(name, direction, up), ...]``.

    ``direction`` points from the surface to the camera.  For a hemisphere
    (``'left'`` or ``'right'``, RAS coordinates) the views are lateral and
    medial; otherwise along the axis in which the surface is thinnest.
    """
    v = np.asarray(vertices, dtype=float)
    if hemisphere in ("left", "right"):
        sign = -1.0 if hemisphere == "left" else 1.0
        x = np.array([1.0, 0.0, 0.0])
        up = (0.0, 0.0, 1.0)
        return [("lateral", sign * x, up), ("medial", -sign * x, up)]
    axis = int(np.argmin(np.ptp(v, axis=0)))
    e = np.zeros(3)
    e[axis] = 1.0
    up = (0.0, 0.0, 1.0) if axis != 2 else (0.0, 1.0, 0.0)
    name = "xyz"[axis]
    return [(f"seen from +{name}", e, up), (f"seen from -{name}", -e, up)]


def _crop_to_content(images, pad: int = 8):
    """Crop images of one scene to the union of their non-white pixels (plus ``pad``)."""
    rows = cols = None
    for img in images:
        content = np.any(img[..., :3] < 250, axis=2)
        r, c = np.any(content, axis=1), np.any(content, axis=0)
        rows = r if rows is None else rows | r
        cols = c if cols is None else cols | c
    if rows is None or not rows.any():
        return images
    r0, r1 = np.flatnonzero(rows)[[0, -1]]
    c0, c1 = np.flatnonzero(cols)[[0, -1]]
    h, w = images[0].shape[:2]
    r0, c0 = max(0, r0 - pad), max(0, c0 - pad)
    r1, c1 = min(h, r1 + pad + 1), min(w, c1 + pad + 1)
    return [img[r0:r1, c0:c1] for img in images]


def render_scene(add, *, views, size=(560, 460), focus=None, crop: bool = True, centre=None, extent=None):
    """Images of a scene from each view: a list of RGB arrays ``(h, w, 3)``.

    Parameters
    ----------
    add : callable
        ``add(plotter)`` puts the meshes in a fresh off-screen plotter (one per view).
    views : list of (name, direction, up)
        See :func:`surface_views`; the whole scene is fitted in each.
    focus : (point, radius), optional
        Look at ``point`` along each view's direction, close enough to see a
        disc of ``radius``, instead of fitting the scene.
    crop : bool
        Crop the white margins (the same box for every view).
    """
    out = []
    for name, direction, up in views:
        p = offscreen_plotter(window_size=size, border=False)
        try:
            p.set_background("white")
            add(p)
            d = np.asarray(direction, dtype=float)
            if focus is None:
                b = np.asarray(p.bounds, dtype=float).reshape(3, 2)
                c = np.asarray(centre, dtype=float) if centre is not None else b.mean(axis=1)
                span = float(extent) if extent is not None else float(np.ptp(b, axis=1).max())
                p.camera_position = [tuple(c + 3.0 * span * d), tuple(c), tuple(up)]
                p.reset_camera()
            else:
                point, radius = np.asarray(focus[0], dtype=float), float(focus[1])
                p.camera_position = [tuple(point + radius / np.tan(np.radians(15.0)) * d), tuple(point), tuple(up)]
                p.renderer.reset_camera_clipping_range()
            img = p.screenshot(None, return_img=True)
        except RenderError:
            raise
        except Exception as exc:
            raise RenderError(f"rendering the view {name!r} failed ({type(exc).__name__}: {exc})") from exc
        finally:
            p.close()
        out.append(check_rendered(img, f"the view {name!r}")[..., :3])
    return _crop_to_content(out) if crop and focus is None else out


def render_surface(vertices, faces, scalars=None, *, cmap=None, clim=None, views, size=(560, 460),
                   colour="lightgrey", marker=None, marker_radius=None, focus=None, crop: bool = True):
    """Images of a triangle mesh from each view (see :func:`render_scene`).

    Parameters
    ----------
    scalars : ndarray (n_vertices,), optional
        Colour by these values (``cmap``, ``clim``); NaN is drawn light grey.
    marker : sequence of 3 float, optional
        Draw a small sphere here (a source point).
    """
    mesh = polydata(vertices, faces)
    extent = float(np.ptp(np.asarray(vertices), axis=0).max())

    def add(p):
        if scalars is None:
            p.add_mesh(mesh, color=colour, smooth_shading=True)
        else:
            m = mesh.copy()
            m.point_data["values"] = np.asarray(scalars, dtype=float)
            p.add_mesh(m, scalars="values", cmap=cmap, clim=clim, nan_color="lightgrey",
                       smooth_shading=True, show_scalar_bar=False)
        if marker is not None:
            import pyvista as pv

            r = marker_radius if marker_radius is not None else 0.008 * extent
            p.add_mesh(pv.Sphere(radius=r, center=tuple(marker)), color="cyan")

    return render_scene(add, views=views, size=size, focus=focus, crop=crop, centre=np.asarray(mesh.center),
                        extent=extent)

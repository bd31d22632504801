"""drr: digitally reconstructed radiographs on every OpenCL device at once, from NumPy.

Conventions (as the Rust API and the `drr` command):

- World coordinates are DICOM patient coordinates: LPS (x to the patient's left, y to
  posterior, z to superior), millimetres.
- A volume array is indexed ``[z, y, x]`` in C order, as SimpleITK's ``GetArrayFromImage``
  returns it; ``spacing_mm``, ``origin_mm`` and ``dims`` are (x, y, z). For nibabel's
  ``(x, y, z)`` arrays pass ``axis_order="xyz"`` (or ``arr.T``).
- Images are float32 ``(rows, cols)``, row 0 the detector's top row; line integrals of
  attenuation (dimensionless), or transmitted fractions with ``exponential=True``.
- A pose is ``(rx, ry, rz, tx, ty, tz)``: rotations in degrees about the world x, y, z axes
  through the volume's centre (x first), then a translation in mm.

Quick start::

    import drr
    vol = drr.Volume.phantom((128, 128, 96))
    with drr.Renderer(vol) as r:
        img = r.render(drr.ConeBeam(gantry_angle_deg=90, dim=(256, 256)))
    drr.write_image("ap.png", img)
"""

from ._drr import (
    DEFAULT_GRAPH,
    Camera,
    ConeBeam,
    Device,
    GraphError,
    Matrix,
    RenderError,
    Renderer,
    Volume,
    __version__,
    devices,
    register,
    write_image,
)

__all__ = [
    "DEFAULT_GRAPH",
    "Camera",
    "ConeBeam",
    "Device",
    "GraphError",
    "Matrix",
    "RenderError",
    "Renderer",
    "Volume",
    "__version__",
    "devices",
    "register",
    "write_image",
]

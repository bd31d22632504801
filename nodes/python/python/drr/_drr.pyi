"""Type stubs of drr's extension module (nodes/python/src). Conventions: world coordinates are
DICOM patient coordinates (LPS, mm); volume arrays are indexed [z, y, x] in C order (SimpleITK's
GetArrayFromImage) while spacing, origin and dims are (x, y, z); images are float32
(rows, cols) with row 0 the detector's top row."""

import os
from types import TracebackType
from typing import Any, Literal, Optional, Sequence, Tuple, Type, Union

import numpy as np
import numpy.typing as npt

__version__: str
DEFAULT_GRAPH: str
"""The built-in sort-last pipeline (graphs/default.ron) as RON text."""

_Vec3 = Union[Sequence[float], npt.NDArray[np.floating[Any]]]
_Mat3 = Union[Sequence[Sequence[float]], Sequence[float], npt.NDArray[np.floating[Any]]]
_Pose = Union[Sequence[float], npt.NDArray[np.floating[Any]]]
_View = Union["ConeBeam", "Camera", "Matrix"]
_Path = Union[str, "os.PathLike[str]"]

class GraphError(ValueError):
    """A pipeline graph (RON) that cannot be used. The message is the CLI's (file:line:col,
    with a hint); `path`, `line` and `column` locate the first problem (None where unknown);
    `problems` lists (line, column, message) for every one."""

    path: Optional[str]
    line: Optional[int]
    column: Optional[int]
    problems: list[Tuple[Optional[int], Optional[int], str]]

class RenderError(RuntimeError):
    """Planning or rendering failed on the devices: out of memory on every device, a device
    lost with none left, no OpenCL runtime for an explicit device list, a closed renderer."""

class Device:
    """One OpenCL device, as `drr devices` lists it."""

    index: int
    """What `devices=` takes to name it."""
    label: str
    """"gpu0", "cpu1": the label plans, traces and errors use."""
    name: str
    platform: str
    kind: str
    """"gpu", "cpu", "accelerator" or "other"."""
    memory_bytes: int
    max_alloc_bytes: int
    compute_units: int
    clock_mhz: int
    rays_per_s: Optional[float]
    """Rays per second in a short calibration render on the device alone (None when not
    calibrated or when that failed): what load-balanced bricks are sized by."""
    nominal_rate: float
    """Compute units x clock x lanes: the estimate where calibration is missing."""

def devices(calibrate: bool = True) -> list[Device]:
    """Every OpenCL device; with `calibrate`, each device's speed from a short render on it
    alone (as `drr devices`). Raises RenderError when there is no OpenCL runtime."""

class Volume:
    """A CT volume: voxel values on a grid placed in the world (LPS, mm) by its origin, spacing
    and direction. Immutable; renderers share it, never copy it."""

    @staticmethod
    def read(path: _Path) -> Volume:
        """Reads NIfTI (.nii, .nii.gz), a DICOM series directory (or a .dcm file), MetaImage
        (.mha, .mhd) or NRRD (.nrrd, .nhdr), its orientation honoured (NIfTI's RAS becomes
        LPS). FileNotFoundError/OSError for files, ValueError for bad headers."""

    @staticmethod
    def from_numpy(
        array: npt.NDArray[Any],
        spacing_mm: _Vec3,
        origin_mm: Optional[_Vec3] = None,
        direction: Optional[_Mat3] = None,
        units: Literal["hu", "mu"] = "hu",
        axis_order: Literal["zyx", "xyz"] = "zyx",
        copy: bool = False,
    ) -> Volume:
        """A volume over a 3-D array.

        - `array` is indexed [z, y, x] (C order, SimpleITK's GetArrayFromImage), or [x, y, z]
          with axis_order="xyz" (nibabel's get_fdata(); the same as passing `array.T`).
        - `spacing_mm` and `origin_mm` are (x, y, z); `origin_mm` is the world (LPS) position
          of the centre of voxel (0, 0, 0) (SimpleITK's GetOrigin). `direction` is the 3x3
          matrix whose columns are the world directions of the x, y, z index axes, as 3 rows
          or 9 numbers in row order (SimpleITK's GetDirection); default identity. From a
          nibabel (RAS) affine A: direction = diag(-1, -1, 1) @ A[:3, :3] / spacing, origin
          = diag(-1, -1, 1) @ A[:3, 3].
        - `units`: "hu" (Hounsfield units, converted to attenuation by the graph's HU->mu
          pre-filter) or "mu" (attenuation in 1/mm, rendered as it is).
        - dtypes: int8..int64, uint8..uint64, float32, float64; drr stores float32.

        Copies: a float32 array whose [z, y, x] view is C-contiguous (a C-order [z, y, x]
        array, or a Fortran-order [x, y, z] one with axis_order="xyz") is lent to drr, not
        copied: the Volume keeps the array alive, and writing into the array afterwards
        changes the volume (do not, while renderers use it; pass copy=True for a private
        copy). Any other dtype or layout is converted by NumPy into one new float32 array
        (the one copy). Uploading to the devices copies the voxels into device memory, as
        it must. NaN or infinite voxels raise ValueError."""

    @staticmethod
    def phantom(dims: Tuple[int, int, int],
                extent_mm: Optional[Tuple[float, float, float]] = None) -> Volume:
        """The built-in thorax phantom (HU) on a grid of dims = (x, y, z) voxels covering
        extent_mm (x, y, z; default 400 x 400 x 330 mm), centred on the world origin. The
        anatomy keeps its size in mm: a larger field holds more air around it."""

    @staticmethod
    def ct_like(dims: Tuple[int, int, int]) -> Volume:
        """drr bench's CT-like volume (HU) of dims = (x, y, z): the thorax phantom over a
        340 x 340 mm field with dims[2] slices of 2.5 mm and +-15 HU of deterministic noise,
        as `drr bench --only register --register-cases ct` registers it (512 x 512 x 133)."""

    def to_numpy(self) -> npt.NDArray[np.float32]:
        """The voxels as a read-only float32 array [z, y, x], sharing drr's memory (no copy)."""

    def write(self, path: _Path, compress: bool = False) -> None:
        """Writes MetaImage (.mha, .mhd) or NRRD (.nrrd, .nhdr), float32."""

    @property
    def shape(self) -> Tuple[int, int, int]:
        """(z, y, x): the shape of to_numpy()."""
    @property
    def dims(self) -> Tuple[int, int, int]:
        """(x, y, z) voxels, as files and the Rust API count them."""
    @property
    def spacing_mm(self) -> Tuple[float, float, float]:
        """(x, y, z), mm."""
    @property
    def origin_mm(self) -> Tuple[float, float, float]:
        """World (LPS) position of the centre of voxel (0, 0, 0), mm."""
    @property
    def direction(self) -> list[list[float]]:
        """3x3 rows; the columns are the world directions of the x, y, z index axes."""
    @property
    def centre_mm(self) -> Tuple[float, float, float]:
        """World (LPS) position of the grid's centre, mm: what poses rotate about."""
    @property
    def units(self) -> Literal["hu", "mu"]: ...

class ConeBeam:
    """A cone-beam (or parallel-beam) view by plastimatch's `drr` parameters, as `drr render`'s
    flags. Distances mm, angles degrees, points world (LPS) mm; `dim` and `detector_size_mm`
    are (rows, cols); `image_center` is the (row, col) pixel the central ray hits (default the
    detector centre). Gantry 0 puts the source on the patient's left (+x), 90 anterior (-y).
    `nrm` (detector normal, towards the source) overrides the gantry angle; `vup` is the
    direction of the detector's top row (default +z). Bad values raise ValueError naming the
    keyword."""

    def __init__(
        self,
        gantry_angle_deg: float = 0.0,
        sad_mm: float = 1000.0,
        sid_mm: float = 1500.0,
        dim: Tuple[int, int] = (512, 512),
        detector_size_mm: Tuple[float, float] = (600.0, 600.0),
        image_center: Optional[Tuple[float, float]] = None,
        isocenter_mm: Optional[_Vec3] = None,
        nrm: Optional[_Vec3] = None,
        vup: Optional[_Vec3] = None,
        parallel: bool = False,
    ) -> None: ...
    def sweep(self, num_angles: int, spacing_deg: Optional[float] = None) -> list[ConeBeam]:
        """`num_angles` views at gantry_angle_deg + i * spacing_deg (default 360 / num_angles),
        as `drr render --num-angles`."""
    @property
    def dim(self) -> Tuple[int, int]: ...
    @property
    def gantry_angle_deg(self) -> float: ...
    @property
    def sad_mm(self) -> float: ...
    @property
    def sid_mm(self) -> float: ...
    @property
    def detector_size_mm(self) -> Tuple[float, float]: ...
    @property
    def isocenter_mm(self) -> Tuple[float, float, float]: ...
    @property
    def parallel(self) -> bool: ...
    @property
    def matrix(self) -> Optional[npt.NDArray[np.float64]]:
        """The 3x4 P with (c w, r w, w) = P (x, y, z, 1): pixel column c and row r of a world
        (LPS, mm) point. None for a parallel beam."""
    @property
    def geometry(self) -> dict[str, Any]:
        """Source, detector origin, pixel steps and matrix in world mm (the CLI's
        --geometry-sidecar JSON)."""

class Camera:
    """A pinhole camera x ~ K (R X + t), OpenCV's convention: pixel (u, v) = (col, row), pixel
    centres at integers, row 0 at the top, X in world (LPS) mm. The rays run from the camera
    centre to a detector `sid_mm` in front of it along the optical axis: put it beyond the
    volume."""

    def __init__(
        self, k: _Mat3, r: _Mat3, t: _Vec3, dim: Tuple[int, int], sid_mm: float = 1500.0
    ) -> None: ...
    @property
    def dim(self) -> Tuple[int, int]: ...
    @property
    def matrix(self) -> Optional[npt.NDArray[np.float64]]:
        """P, proportional to K [R | t], scaled so that points in front have w > 0."""
    @property
    def geometry(self) -> dict[str, Any]: ...

class Matrix:
    """A 3x4 projection matrix P: (c w, r w, w) = P (x, y, z, 1) maps a world (LPS, mm) point to
    pixel column c and row r; the detector sits `sid_mm` in front of the camera centre."""

    def __init__(
        self,
        p: Union[Sequence[Sequence[float]], npt.NDArray[np.floating[Any]]],
        dim: Tuple[int, int],
        sid_mm: float = 1500.0,
    ) -> None: ...
    @property
    def dim(self) -> Tuple[int, int]: ...
    @property
    def matrix(self) -> Optional[npt.NDArray[np.float64]]: ...
    @property
    def geometry(self) -> dict[str, Any]: ...

class Renderer:
    """A pipeline graph planned on devices with a volume's bricks uploaded; render views with
    it. The GIL is released while the devices work. Several Python threads may call one
    renderer: their calls run one at a time (a lock, waited on with the GIL released).

    - `graph`: None (the built-in pipeline, graphs/default.ron), a path (str or PathLike), or
      RON text (a str containing "(").
    - `devices`: "all" (as `drr render` without --devices: the graph's placement, else every
      OpenCL device; with no OpenCL runtime, drr's CPU reference kernels, with a warning),
      "reference" (the CPU reference kernels), a list as --devices takes it ("0,2",
      "gpu,cpu"), or a sequence of indices and names.
    - `algorithm` ("exact", "trilinear", "nearest"), `step` (voxels) and `exponential`
      (transmitted fraction exp(-line integral)) edit the graph as the CLI's flags do.
    - `max_detector`: the largest (rows, cols) of the views it will render.
    - `max_batch`: the most views one frame of render_batch renders, each brick marching
      them in one launch (device memory for images and tiles grows with it); 1: a view a
      frame, two frames in flight.

    Memory fallbacks and lost devices are RuntimeWarnings; failures are RenderError."""

    def __init__(
        self,
        volume: Volume,
        graph: Optional[Union[str, "os.PathLike[str]"]] = None,
        devices: Union[str, Sequence[Union[int, str]]] = "all",
        algorithm: Optional[Literal["exact", "trilinear", "nearest"]] = None,
        step: Optional[float] = None,
        exponential: bool = False,
        max_detector: Tuple[int, int] = (512, 512),
        max_batch: int = 1,
    ) -> None: ...
    def render(self, view: _View, pose: Optional[_Pose] = None) -> npt.NDArray[np.float32]:
        """One DRR, float32 (rows, cols), a new array (torch.from_numpy shares it). `pose` =
        (rx, ry, rz, tx, ty, tz) moves the volume: degrees about the world axes through its
        centre (x first), then mm."""
    def render_batch(
        self,
        views: Union[_View, Sequence[_View]],
        poses: Optional[Union[Sequence[_Pose], npt.NDArray[np.floating[Any]]]] = None,
    ) -> npt.NDArray[np.float32]:
        """DRRs as one float32 (N, rows, cols) array: views with poses (as many of each, or
        one of either), in frames of max_batch views, two in flight; each pixel is copied
        once, from drr's output buffer into the array. Every view needs the same dim."""
    def trace(self, path: _Path) -> None:
        """Writes a Chrome/Perfetto trace (JSON) of the setup and the last render call's frames."""
    def profile(self) -> str:
        """Each node's share of every device's time in the last render call's frames (the
        table `drr render --profile` prints); ValueError before anything is rendered."""
    @property
    def plan(self) -> str:
        """The plan (bricks, devices, queues), as `drr render --plan` prints it."""
    @property
    def devices(self) -> list[str]:
        """Labels of the devices holding bricks ("cpu0", "gpu1")."""
    @property
    def backend(self) -> Literal["opencl", "reference"]: ...
    @property
    def volume(self) -> Volume: ...
    @property
    def max_detector(self) -> Tuple[int, int]: ...
    @property
    def max_batch(self) -> int:
        """Views a frame of render_batch renders (1 for graphs with whole-image filters)."""
    def close(self) -> None:
        """Frees the devices' memory now; later calls raise RenderError."""
    def __enter__(self) -> Renderer: ...
    def __exit__(
        self,
        exc_type: Optional[Type[BaseException]],
        exc: Optional[BaseException],
        tb: Optional[TracebackType],
    ) -> bool: ...
    def _rust_loop(self, view: _View, n: int, pose: Optional[_Pose] = None) -> list[float]:
        """Benchmark aid: seconds of each of `n` calls of the Rust API in a Rust loop."""

def write_image(path: _Path, image: npt.ArrayLike) -> str:
    """Writes a (rows, cols) image or an (N, rows, cols) stack with drr's writers, the format
    by extension: .png (16-bit, windowed to [min, max]), .tif/.tiff, .pfm, .npy, .raw (+ .mhd).
    A stack is one .npy, or numbered files (drr0000.png, ...). Atomic. Returns what it wrote."""

class RegistrationResult:
    """How a registration ended: the pose found and how the search went."""

    @property
    def pose(self) -> Tuple[float, float, float, float, float, float]:
        """(rx, ry, rz, tx, ty, tz): degrees about the volume's centre (x first), then mm, as
        Renderer.render(view, pose=...) takes it."""
    @property
    def metric(self) -> float:
        """The similarity at `pose`, the mean over the targets (higher is more similar)."""
    @property
    def initial_metric(self) -> float:
        """The similarity at the initial pose, at the first stage's detector size."""
    @property
    def history(self) -> list[float]:
        """The best similarity after each iteration of every stage."""
    @property
    def evaluations(self) -> int:
        """Poses evaluated (each renders one image per target)."""
    @property
    def renders(self) -> int:
        """Images rendered: poses x targets."""
    @property
    def seconds(self) -> float: ...
    @property
    def converged(self) -> bool:
        """Whether the last stage (the one that decides the pose) converged."""
    @property
    def stop(self) -> str:
        """Why the last stage stopped, in words."""
    @property
    def stages(self) -> list[dict[str, Any]]:
        """Each stage: optimizer, detector_factor, level, evaluations, iterations, seconds,
        metric, converged, stop."""
    def to_json(self) -> str:
        """The result as JSON text ("format": "drr registration 1")."""

_Image = Union[npt.ArrayLike, _Path]

def register(
    renderer: Union[Renderer, Sequence[Renderer]],
    targets: Union[_Image, Sequence[_Image]],
    views: Union[_View, Sequence[_View]],
    *,
    masks: Optional[Union[npt.ArrayLike, Sequence[Optional[npt.ArrayLike]]]] = None,
    mask_border: int = 0,
    metric: Literal["gradncc", "ncc", "mncc", "mi", "nmi"] = "gradncc",
    initial_pose: Optional[_Pose] = None,
    stages: Optional[Sequence[dict[str, Any]]] = None,
    pyramid: Optional[Union[str, Sequence[int]]] = None,
    radius_mm: float = 100.0,
    intensity: Literal["auto", "as-stored", "inverted", "linear-transmission"] = "auto",
) -> RegistrationResult:
    """2D/3D registration: the volume pose whose DRRs best match `targets`, each seen from its
    view; several views (AP and lateral) are registered jointly (the mean of their
    similarities). Targets are (rows, cols) arrays, bright where attenuation is high (a DRR's
    line integral, a log X-ray), or image files (PNG, TIFF, PFM, NPY, DICOM) converted as
    `intensity` says; a (N, rows, cols) array is N targets. `masks`: one per target (None for
    none), the target's shape, bool/uint8/float: a pixel weighs value / the mask's largest, so
    0 (False) drops it (burnt-in text, collimator edges), as `drr register --target-mask`;
    `mask_border` drops that many pixels along each edge (`--mask-border`). `stages`: None
    (CMA-ES on a half-size detector, then Nelder-Mead at full size) or dicts with `optimizer`
    ("cmaes" | "nelder-mead"), `detector_factor`, `level` (which of several renderers) and the
    optimizer's options (cmaes: population, sigma, max_evaluations, tol_x, tol_f, seed;
    nelder-mead: step, max_evaluations, tol_x, tol_f), in units of 1 degree = the arc at
    `radius_mm` about the volume centre. `pyramid`: one volume factor per stage ([2, 1] or
    "2,1", as `--pyramid`): that stage marches the volume averaged F³ voxels into one, on
    renderers made from `renderer` for the call. Bad input
    raises ValueError naming the keyword (`views[1]`, `masks[0]`, `pyramid`); a
    missing file FileNotFoundError; failed renders RenderError. The GIL is released while it
    runs; the renderers are held for the whole run."""

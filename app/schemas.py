"""Pydantic models at the HTTP edge (spec/api.md). The core never sees these."""

from __future__ import annotations

import json
import math
import re
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator

from services import force, identify, phantom, recognizer, registration
from services.geometry import Drill


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be a finite number (no NaN or inf)")
    return v


Finite = Annotated[float, AfterValidator(_finite)]


def _utc(v: datetime) -> datetime:
    # SQLite hands stored datetimes back without their zone; they are all UTC.
    return v if v.tzinfo is not None else v.replace(tzinfo=UTC)


UtcDatetime = Annotated[datetime, AfterValidator(_utc)]
"""A datetime with its zone (OpenAPI ``date-time`` needs one)."""
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3, description="[x, y, z] in mm")]
Matrix4 = Annotated[
    list[Annotated[list[Finite], Field(min_length=4, max_length=4)]],
    Field(min_length=4, max_length=4),
]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Health(BaseModel):
    status: Literal["ok"] = "ok"
    version: str


class ErrorOut(BaseModel):
    """Every error answer: a sentence naming the problem."""

    detail: str


class ValidationItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str | None = None


class ValidationErrorOut(ErrorOut):
    """A request that does not match its schema (422): the sentence, and pydantic's list."""

    errors: list[ValidationItem] | None = None


def _error(description: str, model: type[BaseModel] = ErrorOut) -> dict[str, Any]:
    return {"model": model, "description": description}


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: _error("unreadable input (a corrupt or unsupported scan file, for example)"),
    401: _error("no bearer token"),
    403: _error("a wrong bearer token"),
    404: _error("an id that names nothing stored"),
    409: _error("clashes with what is stored"),
    413: _error("the request body is larger than the upload limit"),
    415: _error("a file of an unsupported type"),
    422: _error("invalid parameters or body", ValidationErrorOut),
}
"""The documented error answers of the secured routers (``APIRouter(responses=...)``)."""


# --- scans -----------------------------------------------------------------------------------


class ScanOut(BaseModel):
    id: str
    name: str
    kind: Literal["volume", "cloud", "phantom"]
    created_at: UtcDatetime
    original_filename: str | None
    sha256: str
    n_points: int
    bounds_mm: list[list[float]] = Field(description="[[xmin, ymin, zmin], [xmax, ymax, zmax]]")
    spacing_mm: list[float] | None = Field(
        description="voxel size [x, y, z]; null for a ready cloud"
    )
    origin_mm: list[float] | None = None
    threshold: float | None
    units: str | None = None
    point_volume_mm3: float | None = None
    ground_truth: dict[str, Any] | None = Field(
        default=None, description="phantoms only: the layer surfaces"
    )
    patient_T_image: list[list[float]] = Field(
        description="4x4 rows: image frame -> patient LPS (mm), the DICOM convention"
    )
    frame_source: Literal["dicom", "nifti", "assumed"] = Field(
        description="where patient_T_image came from; 'assumed': the file has no patient "
        "orientation and the image frame is taken as LPS (left-right not verified)"
    )
    warnings: list[str] = Field(
        default_factory=list, description="what was read but may surprise (plain sentences)"
    )
    study: StudyOut | None = Field(
        default=None, description="DICOM scans: what the series says of its study"
    )


class StudyOut(BaseModel):
    """A DICOM scan's study information, read at upload."""

    modality: str | None = None
    series_description: str | None = None
    study_date: str | None = Field(default=None, description="YYYY-MM-DD")
    laterality: str | None = Field(default=None, description="R, L, B (both) or U (unpaired)")
    body_part: str | None = None
    patient_name: str | None = Field(
        default=None,
        description="only when the server's BONEDRILL_SHOW_PATIENT_NAME allows it; else null",
    )


class RenameIn(BaseModel):
    """A new display name for a scan or a plan."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=255, description="shown in lists; not empty")

    @field_validator("name")
    @classmethod
    def _not_blank(cls, v: str) -> str:
        v = v.strip()
        if not v:
            raise ValueError("name must not be empty or only spaces")
        return v


_PH = phantom.PhantomSpec()


class PhantomIn(Strict):
    """Generator options of the synthetic lamellar bone (lengths in mm)."""

    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    cortical1_mm: Finite = Field(default=_PH.cortical1_mm, gt=0, le=10)
    cancellous_mm: Finite = Field(default=_PH.cancellous_mm, gt=0, le=20)
    cortical2_mm: Finite = Field(default=_PH.cortical2_mm, gt=0, le=10)
    bv_tv: Finite = Field(default=_PH.bv_tv, ge=0.05, le=0.6)
    trabecular_spacing_mm: Finite = Field(default=_PH.trabecular_spacing_mm, ge=0.4, le=3)
    cortical_porosity: Finite = Field(default=_PH.cortical_porosity, ge=0, lt=0.5)
    voxel_mm: Finite = Field(default=_PH.voxel_mm, ge=0.02, le=0.5)
    lateral_mm: Finite = Field(default=_PH.lateral_mm, ge=3, le=40)
    margin_mm: Finite = Field(default=_PH.margin_mm, ge=0, le=10)
    tilt_deg: Finite = Field(default=_PH.tilt_deg, ge=0, le=45)
    tilt_azimuth_deg: Finite = Field(default=_PH.tilt_azimuth_deg, ge=-360, le=360)
    curvature_per_mm: Finite = Field(default=_PH.curvature_per_mm, ge=-0.05, le=0.05)
    blur_voxels: Finite = Field(default=_PH.blur_voxels, ge=0, le=3)
    noise: Finite = Field(default=_PH.noise, ge=0, le=0.3)


class PointsOut(BaseModel):
    n_total: int
    points_mm: list[list[float]] = Field(description="a subsample of the cloud, [x, y, z] each")
    density: list[float] | None = Field(
        default=None, description="local point density of each returned point, 0..1 (for colour)"
    )


# --- plans -----------------------------------------------------------------------------------

_DR = Drill()
_MAT = force.Material()  # K_area and E, N/mm^2 (drilling-model.md section 11)
_REC = recognizer.RecognizerSettings()


class DrillIn(Strict):
    diameter_mm: Finite = Field(default=_DR.diameter_mm, gt=0, le=20)
    # No drill point is sharper than 10 degrees; a near-zero angle overflows the cone's
    # 1/tan(angle/2) into inf and NaN depths.
    vertex_angle_deg: Finite = Field(default=_DR.vertex_angle_deg, ge=10, lt=180)
    # The switch prediction replays the curve at 1 kHz: path / feed seconds of samples, so a
    # creeping feed (1e-4 mm/s: 6 minutes of CPU for one request) would starve the live runs.
    feed_mm_s: Finite = Field(default=_DR.feed_mm_s, ge=0.05, le=50)
    spindle_rpm: Finite = Field(default=_DR.spindle_rpm, ge=0, le=100_000)


class SimulationIn(Strict):
    """Simulation options; ``step_mm`` and ``w_seg_mm`` null: chosen from the scan's voxels."""

    # 1 um is far below any scan's point spacing; smaller steps only make huge arrays.
    step_mm: Finite | None = Field(
        default=None, ge=0.001, le=1, description="simulation step dx; null: from the scan"
    )
    a: Finite = Field(default=0.5, gt=0, lt=1)
    layer_rule: Literal["point", "tip"] = "point"
    x_start_mm: Finite = Field(default=-1.0, ge=-50, le=0)
    overrun_mm: Finite = Field(default=2.0, ge=0, le=50)
    w_seg_mm: Finite | None = Field(
        default=None, gt=0, le=10, description="smoothing window; null: from the scan"
    )


class MaterialIn(Strict):
    """K_area: N per mm^2 of bone cross-section removed; E: N/mm^2 (drilling-model.md 11)."""

    K_p1: Finite = Field(default=_MAT.K_p1, ge=0)
    K_s: Finite = Field(default=_MAT.K_s, ge=0)
    K_p2: Finite = Field(default=_MAT.K_p2, ge=0)
    E_p1: Finite = Field(default=_MAT.E_p1, ge=0)
    E_p2: Finite = Field(default=_MAT.E_p2, ge=0)


class RecognitionIn(Strict):
    """Eq. 6 ratios and the recognizer of spec section 8 (k2 default 0.3 as in spec section 6)."""

    k1: Finite = Field(default=0.5, gt=0, lt=1)
    k2: Finite = Field(default=0.3, gt=0, lt=1)
    debounce_s: Finite = Field(default=_REC.debounce_s, ge=0, le=5)
    stop_at: Literal[3, 4, 5] | None = 4
    tare_s: Finite = Field(default=_REC.tare_s, ge=0, le=10)
    filter_window_s: Finite = Field(default=_REC.filter_window_s, gt=0, le=1)
    axis_sensor: Vec3 = Field(default_factory=lambda: list(_REC.axis_sensor))
    depth_margin_mm: Finite = Field(default=_REC.depth_margin_mm, ge=0, le=20)
    ceiling_factor: Finite = Field(default=_REC.ceiling_factor, gt=1, le=100)
    stall_timeout_s: Finite = Field(default=_REC.stall_timeout_s, gt=0, le=10)


MAX_PATH_MM = 300.0
"""Longest accepted screw path (entry to target, mm): longer than any bone a screw crosses, and
it bounds the work of one simulation and its switch prediction (issue 14)."""


class PlanParams(Strict):
    entry_mm: Vec3
    target_mm: Vec3
    drill: DrillIn = Field(default_factory=DrillIn)
    simulation: SimulationIn = Field(default_factory=SimulationIn)
    material: MaterialIn = Field(default_factory=MaterialIn)
    recognition: RecognitionIn = Field(default_factory=RecognitionIn)

    @model_validator(mode="after")
    def _bounded_path(self) -> PlanParams:
        length_mm = math.dist(self.entry_mm, self.target_mm)
        if length_mm > MAX_PATH_MM:
            raise ValueError(
                f"the path from entry_mm to target_mm is {length_mm:.1f} mm long; at most "
                f"{MAX_PATH_MM:.0f} mm is accepted"
            )
        return self

    @model_validator(mode="before")
    @classmethod
    def _stored_format_marker(cls, data: Any) -> Any:
        # Stored rows carry "params_version" (app/plans.py reads it to migrate old ones);
        # a reader that validates a current row directly must not fail on it.
        if isinstance(data, dict) and data.get("params_version") == STORED_PARAMS_VERSION:
            data = {k: v for k, v in data.items() if k != "params_version"}
        return data


STORED_PARAMS_VERSION = 2
"""``params_version`` of ``PlanRow.params`` holding the material in K_area."""


class PlanIn(PlanParams):
    scan_id: str
    name: str = Field(default="", max_length=255)


class PlanOut(PlanIn):
    id: str
    created_at: UtcDatetime
    bone_T_image: Matrix4 | None = None
    entry_bone_mm: list[float] | None = None
    target_bone_mm: list[float] | None = None
    registration: dict[str, Any] | None = None
    simulation_summary: dict[str, Any] | None = Field(
        default=None, description="boundaries, key parameters, thresholds, predicted switches"
    )


class SimulateIn(Strict):
    """Optional overrides, applied to this simulation only (the stored plan is not changed)."""

    drill: DrillIn | None = None
    simulation: SimulationIn | None = None
    material: MaterialIn | None = None
    recognition: RecognitionIn | None = None


class Boundaries(BaseModel):
    B1: float | None
    B2: float | None
    B3: float | None
    B4: float | None


class KeyParametersOut(BaseModel):
    f_peak1: float | None
    f_peak2: float | None
    f_s: float | None
    h_p1: float | None
    h_s: float | None
    h_p2: float | None


class ThresholdsOut(BaseModel):
    f_th1: float | None
    f_th2: float | None
    f_th3: float | None
    f_th4: float | None


class SwitchPositions(BaseModel):
    P_s2: float | None = None
    P_s3: float | None = None
    P_s4: float | None = None
    P_s5: float | None = None


class LayerOut(BaseModel):
    """One layer the path crosses, judged on the swept bone volume fraction."""

    kind: Literal["cortical", "cancellous", "marrow"]
    start_mm: float
    end_mm: float
    bvtv: float = Field(description="mean bone volume fraction in the layer, 0..1")


class SafetyOut(BaseModel):
    """Whether the plan's automatic stop can work, and why not (plain sentences)."""

    stop_feasible: bool
    reasons: list[str]
    stop_depth_mm: float | None = Field(description="predicted depth of the automatic STOP")
    margin_to_far_surface_mm: float | None = Field(
        description="far bone surface (B4) minus the predicted stop depth"
    )


class SimulationOut(BaseModel):
    depth_mm: list[float]
    force_N: list[float]
    cutting_N: list[float]
    elastic_N: list[float]
    density: list[float] = Field(
        description="bone volume removed per mm of feed (mm^3/mm), all layers together"
    )
    tip_layer: list[int] = Field(description="0 air, 1 cortical 1, 2 cancellous, 3 cortical 2")
    boundaries_mm: Boundaries
    key_parameters: KeyParametersOut
    thresholds: ThresholdsOut
    predicted_switch_mm: SwitchPositions
    step_mm: float = Field(description="the step used (the plan's, or chosen from the scan)")
    w_seg_mm: float = Field(description="the smoothing window used")
    a: float
    layer_rule: str
    point_volume_mm3: float | None
    bvtv: list[float] = Field(description="swept bone volume fraction per depth, 0..1")
    layers: list[LayerOut]
    safety: SafetyOut
    K_area_N_mm2: dict[str, float] | None = Field(
        description="resolution-independent K (N per mm^2 of bone cross-section removed)"
    )
    units: dict[str, str]
    warnings: list[str]


# --- identification ------------------------------------------------------------------------


class IdentifyIn(Strict):
    depth_mm: Annotated[list[Finite], Field(min_length=2)]
    force_N: Annotated[list[Finite], Field(min_length=2)]
    layer_rule: Literal["point", "tip"] | None = None


class LayerFitOut(BaseModel):
    rmse_N: float | None
    r2: float | None
    n: int
    fitted: bool
    reason: str | None = None


class IdentifyOut(BaseModel):
    material: MaterialIn
    layers: dict[str, LayerFitOut]
    rmse_N: float | None
    converged: bool
    message: str
    a_fixed: float

    @classmethod
    def fields_of(cls, fit: identify.MaterialFit) -> dict[str, Any]:
        """The fields of a core fit result (subclasses add their own)."""
        return {
            "material": MaterialIn(
                **dict(zip(identify.PARAMETER_NAMES, fit.material.as_tuple(), strict=True))
            ),
            "layers": {
                name: LayerFitOut(
                    rmse_N=lf.rmse_n, r2=lf.r2, n=lf.n, fitted=lf.fitted, reason=lf.reason
                )
                for name, lf in fit.layers.items()
            },
            "rmse_N": fit.rmse_n,
            "converged": fit.converged,
            "message": fit.message,
            "a_fixed": fit.a_fixed,
        }


# --- registration --------------------------------------------------------------------------


class RegistrationIn(Strict):
    image_points: Annotated[list[Vec3], Field(min_length=1, max_length=1000)]
    bone_points: Annotated[list[Vec3], Field(min_length=1, max_length=1000)]
    target_image_points: list[Vec3] | None = Field(
        default=None, max_length=1000, description="known targets, to measure the TRE there"
    )
    target_bone_points: list[Vec3] | None = Field(default=None, max_length=1000)
    plan_id: str | None = Field(default=None, description="store the transform on this plan")
    store: bool = Field(
        default=True,
        description="false: judge against the plan (TRE at its entry and target) without storing",
    )
    accept_high_fre: bool = Field(
        default=False,
        description="store on the plan although FRE is above BONEDRILL_MAX_FRE_MM "
        "(the plan then carries a red mark)",
    )
    surface_points: list[Vec3] | None = Field(
        default=None,
        min_length=6,
        max_length=5000,
        description="points digitized on the exposed bone surface, bone frame (mm): "
        "refine by point-to-plane ICP against the plan's scan (needs plan_id)",
    )
    max_shift_mm: Finite = Field(
        default=3.0, gt=0, le=20, description="refuse a refinement that moves entry or target more"
    )


class FindingOut(BaseModel):
    code: str
    severity: Literal["warning", "refuse"]
    message: str
    fiducials: list[int] = Field(description="0-based indices of the fiducials concerned")


class AtEntryTarget(BaseModel):
    entry: float
    target: float


class RefinementOut(BaseModel):
    """Surface refinement by point-to-plane ICP (open3d) against the scan's bone surface."""

    accepted: bool
    reason: str | None = Field(description="why the refinement was refused, when it was")
    converged: bool
    fitness: float = Field(description="fraction of the surface points within reach of the scan")
    inlier_rmse_mm: float | None
    surface_rms_mm: float | None = Field(description="RMS point-to-plane distance after ICP")
    shift_mm: AtEntryTarget = Field(description="how far the refinement moves entry and target")
    uncertainty_mm: float | None = Field(
        description="noise-only uncertainty of the refined entry/target (1 SD, worst direction)"
    )
    n_points: int
    n_surface: int
    paired_bone_T_image: list[list[float]] = Field(description="the paired-point transform")
    warnings: list[str]


class RegistrationOut(BaseModel):
    bone_T_image: list[list[float]]
    fre_mm: float
    residuals_mm: list[float]
    leave_one_out_error_mm: list[float | None] = Field(
        description="distance at each fiducial from where the others put it (None when N < 4)"
    )
    flagged_fiducials: list[int] = Field(description="0-based: the outlier or a swapped pair")
    scale: float = Field(description="best-fit similarity scale; 1 for consistent units")
    fle_mm: float = Field(description="fiducial localisation error estimated from FRE")
    tre_mm: AtEntryTarget | None = Field(
        default=None, description="expected RMS TRE at the plan's entry and target (Fitzpatrick)"
    )
    tre_p95_mm: AtEntryTarget | None = Field(default=None, description="95th percentile of it")
    tre_sentence: str | None = None
    observed_tre_mm: float | None = Field(
        default=None, description="RMS error measured at the given targets"
    )
    target_errors_mm: list[float] | None = None
    warnings: list[str]
    findings: list[FindingOut]
    refinement: RefinementOut | None = None
    plan_id: str | None = None
    stored: bool = False
    accepted_high_fre: bool = False


# --- runs ----------------------------------------------------------------------------------


class DemoRunIn(Strict):
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    material_scale: Finite = Field(default=1.0, gt=0.2, le=5)
    rate_hz: Finite = Field(default=1000.0, ge=50, le=20_000)
    speed: Finite = Field(default=1.0, gt=0, le=200)
    noise_n: Finite = Field(default=0.05, ge=0, le=5)
    vibration_n: Finite = Field(default=0.2, ge=0, le=5)
    bias_n: Finite = Field(default=1.3, ge=-50, le=50)

    @model_validator(mode="after")
    def _bounded_rate(self) -> DemoRunIn:
        if self.rate_hz * self.speed > MAX_DEMO_SAMPLES_S:
            raise ValueError(
                f"rate_hz x speed must stay <= {MAX_DEMO_SAMPLES_S:g} samples/s "
                f"(got {self.rate_hz * self.speed:g}): a demo must not starve live robots"
            )
        return self


MAX_DEMO_SAMPLES_S = 100_000


class DemoRunOut(BaseModel):
    run_id: str


class TransitionOut(BaseModel):
    seq: int
    t_s: float
    depth_mm: float
    kind: Literal["state", "stop"]
    state: int
    state_name: str
    reason: str | None


class RunSamplesOut(BaseModel):
    t_s: list[float]
    depth_mm: list[float]
    thrust_N: list[float]
    state: list[int]
    wrench: list[list[float]] | None = None


class RunOut(BaseModel):
    id: str
    plan_id: str
    source: str
    created_at: UtcDatetime
    updated_at: UtcDatetime
    active: bool
    n_samples: int
    """Samples recognized (those of a live run that may still wait for storage included)."""
    stored_through: int
    """The last sample number stored, every earlier one stored too; -1 for none."""
    gaps: list[tuple[int, int]] = []
    """Sample numbers recognized but not stored while storage failed (first, last); a resume
    continues from ``stored_through + 1``, so the robot sends them again."""
    state: int
    state_name: str
    stop: bool
    reason: str | None
    switch_positions: SwitchPositions
    transitions: list[TransitionOut]
    accuracy: dict[str, Any] | None
    samples: RunSamplesOut | None = None


ID_PATTERN = r"^[0-9a-f]{32}$"
"""Ids of scans, plans and runs: 32 lowercase hex digits (``uuid4().hex``)."""
MAX_REGISTRATION_BYTES = 64 * 1024
"""Largest accepted ``registration`` field of an imported plan, as compact JSON (1,000
fiducials' residuals take about 20 KB)."""


def _check_rigid(m: list[list[float]]) -> None:
    try:
        registration.validate_rigid(m)
    except registration.InvalidTransform as exc:
        raise ValueError(f"bone_T_image is not rigid: {exc}") from None


def _finite_json(v: Any, where: str, depth: int = 0) -> None:
    if depth > 8:
        raise ValueError(f"{where} is nested too deeply (at most 8 levels)")
    if isinstance(v, float) and not math.isfinite(v):
        raise ValueError(f"{where} holds a non-finite number (NaN or inf)")
    if isinstance(v, dict):
        for k, x in v.items():
            _finite_json(x, f"{where}.{k}", depth + 1)
    elif isinstance(v, list):
        for i, x in enumerate(v):
            _finite_json(x, f"{where}[{i}]", depth + 1)


class ExportDoc(BaseModel):
    """The versioned plan document: everything needed to reproduce the plan."""

    model_config = ConfigDict(extra="forbid")

    format: Literal["bonedrill-plan"] = "bonedrill-plan"
    version: Literal[1, 2] = Field(
        default=2, description="2: material in K_area; 1: per-point K (migrated on import)"
    )
    plan: PlanOut
    scan: dict[str, Any] = Field(description="scan reference: id, name, kind, sha256, n_points...")
    path_bone: dict[str, Any] | None = Field(
        default=None, description="entry/target in the bone frame when registered"
    )


class ImportDoc(ExportDoc):
    """An exported plan document as ``POST /api/plans/import`` accepts it.

    Beyond the export's form: the plan's and scan's ids are 32 lowercase hex digits (they
    become file names, header values and database keys), ``registration`` is at most
    :data:`MAX_REGISTRATION_BYTES` of JSON with finite numbers, and ``bone_T_image`` is rigid
    (orthonormal rotation, det +1, last row ``[0, 0, 0, 1]``).
    """

    @model_validator(mode="after")
    def _trusted_fields(self) -> ImportDoc:
        p = self.plan
        for name, value in (("plan.id", p.id), ("plan.scan_id", p.scan_id)):
            if not re.fullmatch(ID_PATTERN, value):
                raise ValueError(
                    f"{name} must be 32 lowercase hex digits (as exported), got {value[:40]!r}"
                    + ("..." if len(value) > 40 else "")
                )
        if p.registration is not None:
            _finite_json(p.registration, "plan.registration")
            size = len(json.dumps(p.registration, separators=(",", ":"), allow_nan=False))
            if size > MAX_REGISTRATION_BYTES:
                raise ValueError(
                    f"plan.registration is {size} bytes of JSON; at most "
                    f"{MAX_REGISTRATION_BYTES} are accepted"
                )
        if p.bone_T_image is not None:
            _check_rigid(p.bone_T_image)
        return self


# --- meta ----------------------------------------------------------------------------------


class LabelOut(BaseModel):
    code: int
    key: str
    name: str
    colour: str = Field(description="#rrggbb")


class MetaOut(BaseModel):
    """Names, units and colours of drilling states and layers (one source: services.labels)."""

    states: list[LabelOut]
    layers: list[LabelOut]
    layer_kinds: list[LabelOut]
    stop_colour: str
    units: dict[str, str]


# --- trajectory sweep (issue 18.4) ---------------------------------------------------------

MAX_SWEEP_CANDIDATES = 5000
"""Most candidates one sweep request may ask for (bounded work)."""


class SweepIn(Strict):
    """Where to look around the plan: entry radius, direction cone, how many candidates."""

    radius_mm: Finite = Field(
        default=2.0, ge=0, le=20, description="largest offset of a candidate's entry (mm)"
    )
    cone_deg: Finite = Field(
        default=10.0, ge=0, le=45, description="largest angle to the plan's axis (deg)"
    )
    n_candidates: int = Field(
        default=1000,
        ge=1,
        le=MAX_SWEEP_CANDIDATES,
        description=f"candidates, the plan itself first (at most {MAX_SWEEP_CANDIDATES})",
    )


class SweepCandidateOut(BaseModel):
    """One candidate path and how its automatic stop would work."""

    number: int = Field(description="0 is the plan itself")
    rank: int | None = Field(description="1 = best feasible; None when not feasible")
    entry_mm: list[float]
    target_mm: list[float]
    offset_mm: list[float] = Field(description="offset from the plan's surface point along e1, e2")
    tilt_deg: float
    tilt_azimuth_deg: float = Field(description="direction of the tilt, from e1 towards e2")
    surface_entry_mm: list[float] | None = Field(description="where it meets the bone (B1)")
    stop_feasible: bool
    reasons: list[str]
    h_p1_mm: float | None
    h_p2_mm: float | None
    cortical_purchase_mm: float | None = Field(description="h_p1 + h_p2 along the path")
    margin_th1_n: float | None = Field(description="f_th1's distance to 0 N and to f_peak1")
    margin_th2_n: float | None = Field(description="f_th2's distance to f_peak1 and to f_s")
    margin_th3_n: float | None = Field(description="f_th3's distance to f_peak2 and to f_s")
    margin_th4_n: float | None = Field(description="f_th4's distance to 0 N and to f_peak2")
    predicted_switch_mm: SwitchPositions
    stop_depth_mm: float | None
    margin_to_far_surface_mm: float | None


class SweepFrame(BaseModel):
    e1: list[float]
    e2: list[float]
    axis: list[float]


class SweepOut(BaseModel):
    """Every candidate around the plan, the feasible ones ranked (see services/sweep.py)."""

    plan_id: str
    radius_mm: float
    cone_deg: float
    n_feasible: int
    ranking: list[int] = Field(description="candidate numbers of the feasible ones, best first")
    best: SweepCandidateOut | None
    surface_point_mm: list[float] = Field(description="the plan's surface point S0 (image, mm)")
    frame: SweepFrame = Field(description="axes of the map (image frame)")
    candidates: list[SweepCandidateOut]
    warnings: list[str]
    executor: Literal["process-pool", "dask"]
    elapsed_ms: float

"""A BIDS-App over the cohort engine: BIDS (derivatives) in, BIDS derivatives out.

:func:`smooth_bids` is ``hksmooth bids BIDS_DIR OUTPUT_DIR participant``.  It
selects the files of a BIDS dataset (an fMRIPrep derivatives folder, or a raw
dataset) by their entities, pairs each volume with the brain mask that shares
its entities (``..._desc-brain_mask.nii.gz``) and each ``hemi-L|R`` GIfTI data
file with its surface, and smooths them all on :func:`hksmooth.smooth_cohort`
(one domain per distinct mask or surface, Dask workers, a manifest, resume).

Outputs keep the input's path below the dataset and every entity, with a
``desc`` label of their own (:func:`smoothed_desc`: ``desc-preproc`` at FWHM
6 becomes ``desc-preprocHKS6mm``), a JSON sidecar each (the input sidecar's
fields, ``Sources`` as BIDS URIs, and the provenance of
:func:`hksmooth.provenance.smoothing_provenance` with BIDS keys), and
``OUTPUT_DIR/dataset_description.json`` (``DatasetType: derivative``).

Every check runs before anything is written: a dataset without
``dataset_description.json``, a label that names no subject, a selection that
matches no file, a volume without a mask, a surface file without its mesh,
or outputs that exist (without ``force`` or ``resume``) raise
:class:`~hksmooth.errors.InputDataError` (or the file errors of
:mod:`hksmooth.io`) and leave ``OUTPUT_DIR`` as it was.

Filenames are parsed here (:class:`BIDSName`, the BIDS rule
``key-value_..._suffix.extension``); pybids is not needed to run, and the
tests use it to read the outputs as an independent reader.
"""

from __future__ import annotations

import json
import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from ._version import __version__
from .errors import InputDataError
from .io import InputFileError, OutputFileError, atomic_write

__all__ = [
    "BIDSName",
    "BIDSPlan",
    "BIDSRun",
    "plan_bids",
    "smooth_bids",
    "smoothed_desc",
    "ENTITY_ORDER",
    "DATASET_DESCRIPTION",
]

logger = logging.getLogger(__name__)

DATASET_DESCRIPTION = "dataset_description.json"
#: the entities of BIDS filenames in their prescribed order (a new ``desc`` goes where it belongs)
ENTITY_ORDER = (
    "sub", "ses", "sample", "task", "tracksys", "acq", "nuc", "voi", "ce", "trc", "stain", "rec", "dir", "run",
    "mod", "echo", "flip", "inv", "mt", "part", "proc", "hemi", "space", "split", "recording", "chunk", "seg",
    "res", "den", "label", "desc",
)
#: extensions of the files smoothed: volumes, and per-vertex data of a hemisphere's surface
VOLUME_EXTENSIONS = (".nii.gz", ".nii")
SURFACE_DATA_EXTENSIONS = (".func.gii", ".shape.gii")
#: the surface a hemisphere's data are smoothed on, by its BIDS suffix (``..._hemi-L_midthickness.surf.gii``)
SURFACE_SUFFIX = "midthickness"
#: templates whose surfaces nilearn ships (no download): ``space-fsaverage5`` data need no surface file
SHIPPED_TEMPLATES = ("fsaverage5",)
#: the BIDS URI name of the input dataset in ``DatasetLinks`` (``Sources``: ``bids:input:sub-01/...``)
INPUT_LINK = "input"

_ENTITY = re.compile(r"^([a-zA-Z0-9]+)-([a-zA-Z0-9]+)$")
_SUFFIX = re.compile(r"^[a-zA-Z0-9]+$")


# ------------------------------------------------------------------ names
@dataclass(frozen=True)
class BIDSName:
    """A BIDS filename: ``sub-01_task-rest_desc-preproc_bold.nii.gz``.

    Attributes
    ----------
    entities : tuple of (key, value)
        In the order of the name.
    suffix : str
        ``bold``, ``T1w``, ``mask``, ...
    extension : str
        Everything from the first dot: ``.nii.gz``, ``.func.gii``, ``.json``.
    """

    entities: tuple
    suffix: str
    extension: str

    @classmethod
    def parse(cls, name: str):
        """The parts of ``name``, or None when it is not a BIDS filename."""
        stem, dot, rest = name.partition(".")
        if not dot:
            return None
        parts = stem.split("_")
        if len(parts) < 2 or not _SUFFIX.match(parts[-1]):
            return None
        entities = []
        for part in parts[:-1]:
            m = _ENTITY.match(part)
            if m is None or m.group(1) in dict(entities):
                return None
            entities.append((m.group(1), m.group(2)))
        return cls(tuple(entities), parts[-1], "." + rest)

    def get(self, key: str, default=None):
        return dict(self.entities).get(key, default)

    def replace(self, key: str, value) -> BIDSName:
        """The name with entity ``key`` set to ``value`` (inserted in BIDS order), or removed for None."""
        ents = [(k, v) for k, v in self.entities if k != key]
        if value is not None:
            rank = {k: i for i, k in enumerate(ENTITY_ORDER)}
            where = next((i for i, (k, _) in enumerate(ents) if rank.get(k, len(rank)) > rank.get(key, len(rank))),
                         len(ents))
            ents.insert(where, (key, str(value)))
        return BIDSName(tuple(ents), self.suffix, self.extension)

    def with_extension(self, extension: str) -> BIDSName:
        return BIDSName(self.entities, self.suffix, extension)

    def without_desc(self) -> dict:
        """The entities other than ``desc`` (what a file and its mask share)."""
        return {k: v for k, v in self.entities if k != "desc"}

    @property
    def filename(self) -> str:
        return "_".join([f"{k}-{v}" for k, v in self.entities] + [self.suffix]) + self.extension


def _label_number(value: float) -> str:
    """A number as BIDS label characters (alphanumeric): 6 -> '6', 4.5 -> '4p5', 1e-05 -> '1em05'."""
    return f"{value:g}".replace(".", "p").replace("-", "m").replace("+", "")


def smoothed_desc(desc, *, fwhm=None, sigma=None) -> str:
    """The ``desc`` label of a smoothed output: the input's, then ``HKS`` and the bandwidth.

    ``desc-preproc`` at ``fwhm=6`` gives ``preprocHKS6mm``; ``fwhm=4.5``
    ``preprocHKS4p5mm``; ``sigma=3.2`` (diffusion time, mm^2)
    ``preprocHKSsigma3p2``; an input without ``desc`` gives ``HKS6mm``.
    """
    if (fwhm is None) == (sigma is None):
        raise InputDataError("give fwhm or sigma, exactly one")
    tag = f"HKS{_label_number(fwhm)}mm" if fwhm is not None else f"HKSsigma{_label_number(sigma)}"
    return f"{desc or ''}{tag}"


# ------------------------------------------------------------------ plan
@dataclass(frozen=True)
class BIDSRun:
    """One file to smooth: where it is, what it is smoothed on, and where it goes."""

    input: Path
    name: BIDSName
    output: Path
    sidecar: Path
    #: the input sidecar's fields and Sources (the provenance is added when the file is smoothed)
    sidecar_fields: dict
    #: a volume's mask (None for surface data)
    mask: Path | None = None
    #: surface data: the mesh path, or ``'fsaverage5:L'`` for a template that nilearn ships
    mesh: str | None = None

    @property
    def is_volume(self) -> bool:
        return self.mesh is None


@dataclass(frozen=True)
class BIDSPlan:
    """What :func:`smooth_bids` will do, found and checked before anything is written."""

    bids_dir: Path
    output_dir: Path
    runs: tuple
    description: dict
    subjects: tuple = field(default=())


def _read_description(bids_dir: Path) -> dict:
    path = bids_dir / DATASET_DESCRIPTION
    if not bids_dir.is_dir():
        raise InputFileError(f"BIDS dataset {bids_dir}: no such directory; check the path")
    if not path.is_file():
        raise InputFileError(
            f"BIDS dataset {bids_dir}: has no {DATASET_DESCRIPTION}; give the dataset's root folder (the one that "
            "holds dataset_description.json and the sub-* folders)"
        )
    try:
        desc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputFileError(f"{path}: is not valid JSON ({exc}); repair or regenerate it") from None
    if not isinstance(desc, dict):
        raise InputFileError(f"{path}: must hold a JSON object")
    return desc


def _labels(values, prefix: str):
    """Labels without their entity prefix (``sub-01`` and ``01`` alike), or None."""
    if not values:
        return None
    return [v[len(prefix) + 1:] if v.startswith(prefix + "-") else v for v in values]


def _bids_files(bids_dir: Path, subjects):
    """``(path, BIDSName)`` of the files below ``sub-*`` (sessions included), in a stable order."""
    for sub in subjects:
        for root, dirs, files in os.walk(bids_dir / f"sub-{sub}"):
            dirs[:] = sorted(d for d in dirs if not d.startswith("."))
            for name in sorted(files):
                parsed = BIDSName.parse(name)
                if parsed is not None and parsed.get("sub") == sub:
                    yield Path(root) / name, parsed


def _input_sidecar(path: Path, name: BIDSName) -> dict:
    """The fields of the input's own JSON sidecar (same name, ``.json``), or {}."""
    side = path.with_name(name.with_extension(".json").filename)
    if not side.is_file():
        return {}
    try:
        fields = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputFileError(f"sidecar {side}: is not valid JSON ({exc}); repair it") from None
    return fields if isinstance(fields, dict) else {}


def _uri(path: Path, bids_dir: Path) -> str:
    """A BIDS URI of a file of the input dataset (``bids:input:sub-01/...``), else a file URI."""
    try:
        rel = Path(os.path.abspath(path)).relative_to(os.path.abspath(bids_dir))
    except ValueError:
        return Path(os.path.abspath(path)).as_uri()
    return f"bids:{INPUT_LINK}:{rel.as_posix()}"


def _find_mask(path: Path, name: BIDSName, masks) -> Path:
    """The brain mask in the file's folder that shares its entities (``desc-brain``, suffix ``mask``)."""
    want = name.without_desc()
    for mpath, mname in masks.get(path.parent, ()):
        if mname.without_desc() == want:
            return mpath
    expected = name.replace("desc", "brain")
    expected = BIDSName(expected.entities, "mask", ".nii.gz").filename
    raise InputDataError(
        f"{path}: has no brain mask with the same entities (expected {path.parent / expected}); "
        "give one with --mask (mask=)"
    )


def _find_mesh(bids_dir: Path, path: Path, name: BIDSName, surface_dir) -> str:
    """The surface of a hemisphere's data file (see :func:`smooth_bids`)."""
    hemi = name.get("hemi")
    want = f"hemi-{hemi}"
    if surface_dir is not None:
        found = sorted(p for p in Path(surface_dir).glob(f"*{want}*_{SURFACE_SUFFIX}.surf.gii")
                       if want in p.name.split("_"))
        if len(found) == 1:
            return str(found[0])
        raise InputDataError(
            f"--surface-dir {surface_dir}: holds {len(found)} files *_{want}_*{SURFACE_SUFFIX}.surf.gii for {path.name}; "
            "it must hold exactly one per hemisphere"
        )
    space = name.get("space")
    if space in SHIPPED_TEMPLATES:
        return f"{space}:{hemi}"
    sub, ses = name.get("sub"), name.get("ses")
    anat = [bids_dir / f"sub-{sub}" / f"ses-{ses}" / "anat"] if ses else []
    anat.append(bids_dir / f"sub-{sub}" / "anat")
    for folder in anat:
        for p in sorted(folder.glob(f"sub-{sub}*_{SURFACE_SUFFIX}.surf.gii")):
            mesh = BIDSName.parse(p.name)
            if mesh is not None and mesh.get("hemi") == hemi and mesh.get("ses") in (None, ses):
                return str(p)
    raise InputDataError(
        f"{path}: no {SURFACE_SUFFIX} surface for hemi-{hemi} (looked for sub-{sub}_hemi-{hemi}_{SURFACE_SUFFIX}"
        f".surf.gii in {anat[-1]}); give the folder of the surfaces with --surface-dir"
        + (f", or data in space {', '.join(SHIPPED_TEMPLATES)}" if space else "")
    )


def plan_bids(bids_dir, output_dir, *, participant_label=None, task=None, space=None, desc="auto",
              suffix="bold", mask=None, surface_dir=None, fwhm=None, sigma=None, resume=False,
              force=False) -> BIDSPlan:
    """Find, pair and name the files of :func:`smooth_bids`; raise on a bad dataset, write nothing."""
    bids_dir, output_dir = Path(bids_dir), Path(output_dir)
    source = _read_description(bids_dir)
    derivative = str(source.get("DatasetType", "raw")).lower() == "derivative"
    # 'auto': fMRIPrep's names, desc-preproc volumes and GIfTI data without desc (raw data: no desc at all)
    auto = desc == "auto"
    if auto:
        desc = "preproc" if derivative else None
    present = sorted(p.name[4:] for p in bids_dir.glob("sub-*") if p.is_dir())
    subjects = _labels(participant_label, "sub")
    if subjects is None:
        subjects = present
    missing = [s for s in subjects if s not in present]
    if missing:
        raise InputDataError(
            f"BIDS dataset {bids_dir}: no subject {', '.join('sub-' + s for s in missing)} "
            f"(it has {', '.join('sub-' + s for s in present) or 'none'}); check --participant-label"
        )
    if not subjects:
        raise InputDataError(f"BIDS dataset {bids_dir}: has no sub-* folder")
    tasks, spaces = _labels(task, "task"), _labels(space, "space")
    try:
        inside = Path(os.path.abspath(output_dir)).relative_to(os.path.abspath(bids_dir)).parts
    except ValueError:
        inside = None
    if inside is not None and (not inside or inside[0].startswith("sub-")):
        raise InputDataError(
            f"output directory {output_dir}: is the input dataset or one of its subjects' folders; give a folder of "
            "its own (e.g. BIDS_DIR/derivatives/hksmooth)"
        )

    selected, masks = [], {}
    for path, name in _bids_files(bids_dir, subjects):
        if name.suffix == "mask" and name.get("desc") == "brain" and name.extension in VOLUME_EXTENSIONS:
            masks.setdefault(path.parent, []).append((path, name))
        if name.suffix != suffix or name.extension not in VOLUME_EXTENSIONS + SURFACE_DATA_EXTENSIONS:
            continue
        surface = name.extension in SURFACE_DATA_EXTENSIONS
        wanted = None if surface and auto else desc
        if name.get("desc") != wanted or (tasks and name.get("task") not in tasks) or \
                (spaces and name.get("space") not in spaces):
            continue
        if surface and name.get("hemi") not in ("L", "R"):
            continue
        selected.append((path, name))
    if not selected:
        what = [f"suffix {suffix}", f"desc {desc}" if desc else "no desc"]
        what += [f"task {', '.join(tasks)}"] if tasks else []
        what += [f"space {', '.join(spaces)}"] if spaces else []
        raise InputDataError(
            f"BIDS dataset {bids_dir}: no file of {', '.join('sub-' + s for s in subjects)} matches "
            f"({', '.join(what)}; volumes .nii[.gz], hemi-L/R .func.gii); check --task, --space, --desc and --suffix"
        )
    bw = dict(fwhm=fwhm) if fwhm is not None else dict(sigma=sigma)
    runs = []
    for path, name in selected:
        rel = path.relative_to(bids_dir)
        out_name = name.replace("desc", smoothed_desc(name.get("desc"), **bw))
        out = output_dir / rel.parent / out_name.filename
        sidecar = out.with_name(out_name.with_extension(".json").filename)
        fields = _input_sidecar(path, name)
        if name.extension in VOLUME_EXTENSIONS:
            m = Path(mask) if mask is not None else _find_mask(path, name, masks)
            fields["Sources"] = [_uri(path, bids_dir), _uri(m, bids_dir)]
            runs.append(BIDSRun(path, name, out, sidecar, fields, mask=m))
        else:
            mesh = _find_mesh(bids_dir, path, name, surface_dir)
            fields["Sources"] = [_uri(path, bids_dir)] + ([] if mesh.split(":")[0] in SHIPPED_TEMPLATES
                                                          else [_uri(Path(mesh), bids_dir)])
            if mesh.split(":")[0] in SHIPPED_TEMPLATES:
                fields["SurfaceMesh"] = f"{mesh.split(':')[0]} {SURFACE_SUFFIX} (nilearn: mean of pial and white)"
            runs.append(BIDSRun(path, name, out, sidecar, fields, mesh=mesh))
    _check_outputs(output_dir, runs, resume=resume, force=force)
    description = {
        "Name": f"hksmooth: heat-kernel smoothing of {source.get('Name', bids_dir.name)}",
        "BIDSVersion": source.get("BIDSVersion", "1.9.0"),
        "DatasetType": "derivative",
        "GeneratedBy": [{"Name": "hksmooth", "Version": __version__}],
        "SourceDatasets": [{"URL": Path(os.path.abspath(bids_dir)).as_uri(),
                            **({"DOI": source["DatasetDOI"]} if source.get("DatasetDOI") else {}),
                            **({"Version": source["DatasetVersion"]} if source.get("DatasetVersion") else {})}],
        "DatasetLinks": {INPUT_LINK: Path(os.path.abspath(bids_dir)).as_uri()},
    }
    return BIDSPlan(bids_dir, output_dir, tuple(runs), description, tuple(subjects))


def _check_outputs(output_dir: Path, runs, *, resume: bool, force: bool):
    from .cohort import MANIFEST_NAME

    if output_dir.exists() and not output_dir.is_dir():
        raise OutputFileError(f"output directory {output_dir}: is a file; give a directory")
    desc = output_dir / DATASET_DESCRIPTION
    if desc.is_file() and not force:
        try:
            made_by = [g.get("Name") for g in json.loads(desc.read_text(encoding="utf-8")).get("GeneratedBy", [])]
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
            made_by = []
        if "hksmooth" not in made_by:
            raise OutputFileError(
                f"output directory {output_dir}: holds another dataset ({desc} names no hksmooth run); give a folder "
                "of its own, or --force"
            )
    if resume or force:
        return
    if (output_dir / MANIFEST_NAME).exists():
        raise OutputFileError(
            f"output directory {output_dir}: holds the manifest of an earlier run; use --resume to continue it, "
            "--force to start again, or another directory"
        )
    there = [p for r in runs for p in (r.output, r.sidecar) if p.exists()]
    if there:
        more = f" (and {len(there) - 1} more)" if len(there) > 1 else ""
        raise OutputFileError(f"output {there[0]}: already exists{more}; use --force to overwrite, or --resume")


# ------------------------------------------------------------------ run
def _template_mesh(template: str, hemi: str):
    """``(vertices, faces)`` of a template's midthickness: the mean of nilearn's pial and white surfaces."""
    try:
        from nilearn import datasets
    except ImportError:
        raise InputDataError(
            f"space-{template} surfaces come from nilearn, which is not installed: pip install nilearn, or give "
            "--surface-dir"
        ) from None
    from .io import load_surface

    paths = datasets.fetch_surf_fsaverage(template)
    side = {"L": "left", "R": "right"}[hemi]
    pial, faces = load_surface(paths[f"pial_{side}"])
    white, faces_white = load_surface(paths[f"white_{side}"])
    if faces.shape != faces_white.shape or (faces != faces_white).any():
        raise InputDataError(f"nilearn's {template} pial and white surfaces do not share their triangles")
    return (pial + white) / 2.0, faces


def smooth_bids(bids_dir, output_dir, *, participant_label=None, task=None, space=None, desc="auto",
                suffix="bold", mask=None, surface_dir=None, fwhm=None, sigma=None, command=None,
                client=None, scheduler=None, n_workers=None, resume=False, force=False, progress=None,
                **options):
    """Smooth the selected files of a BIDS dataset into a BIDS derivatives dataset.

    Parameters
    ----------
    bids_dir : str or Path
        A BIDS dataset (its root: ``dataset_description.json`` and ``sub-*``),
        fMRIPrep's derivatives or raw data.
    output_dir : str or Path
        The derivatives dataset written (created if missing).
    participant_label : sequence of str, optional
        Subjects, with or without ``sub-`` (default: all).
    task, space : sequence of str, optional
        Keep the files with these ``task`` / ``space`` entities.
    desc : str or None
        The ``desc`` of the inputs; ``'auto'`` (default): fMRIPrep's names in
        a derivatives dataset (``desc-preproc`` volumes, GIfTI data without
        ``desc``), files without ``desc`` in a raw one.
    suffix : str
        The BIDS suffix of the inputs (``bold``, ``T1w``, ``dwi``, ...).
    mask : path, optional
        The domain of every volume; by default each volume's brain mask, the
        file of its folder with the same entities, ``desc-brain`` and the
        suffix ``mask``.
    surface_dir : path, optional
        Where the surfaces of ``hemi-L|R`` GIfTI data are: the one
        ``*hemi-L*_midthickness.surf.gii`` (and ``hemi-R``) there.  Without
        it: nilearn's fsaverage5 (midthickness: mean of pial and white) for
        ``space-fsaverage5``, else the subject's
        ``anat/sub-XX_hemi-L_midthickness.surf.gii``.
    fwhm, sigma : float
        Bandwidth, exactly one (mm, or diffusion time mm^2).
    command : sequence of str, optional
        The command line, recorded in ``dataset_description.json``.
    client, scheduler, n_workers, resume, force, progress
        As in :func:`hksmooth.smooth_cohort`.
    **options
        The smoothing options of :func:`hksmooth.smooth_cohort` (``bc``,
        ``method``, ``tol``, ``lumped``, ``connectivity``, ``laplacian``, ...).

    Returns
    -------
    CohortSummary
        One record per file, volumes first, then the surface data by mesh;
        ``summary.manifest`` is ``OUTPUT_DIR/manifest.tsv``.
    """
    from .cohort import CohortSummary, cohort_client, smooth_cohort

    plan = plan_bids(bids_dir, output_dir, participant_label=participant_label, task=task, space=space,
                     desc=desc, suffix=suffix, mask=mask, surface_dir=surface_dir, fwhm=fwhm, sigma=sigma,
                     resume=resume, force=force)
    groups = [[r for r in plan.runs if r.is_volume]]
    for mesh in sorted({r.mesh for r in plan.runs if not r.is_volume}):
        groups.append([r for r in plan.runs if r.mesh == mesh])
    groups = [g for g in groups if g]
    meshes = {}
    for group in groups[1:]:  # every surface read (and a template's built) before anything is written
        mesh = group[0].mesh
        template, _, hemi = mesh.partition(":")
        meshes[mesh] = _template_mesh(template, hemi) if template in SHIPPED_TEMPLATES else mesh
    _write_description(plan, command, force=force)
    logger.info("bids: %d file(s) of %d subject(s) in %d group(s) -> %s", len(plan.runs), len(plan.subjects),
                len(groups), plan.output_dir)
    records, elapsed, manifest = [], 0.0, None
    bandwidth = dict(fwhm=fwhm) if fwhm is not None else dict(sigma=sigma)
    with cohort_client(client, scheduler=scheduler, n_workers=n_workers) as c:
        for k, group in enumerate(groups):
            surface = meshes.get(group[0].mesh)
            opts = dict(options)
            if surface is None:
                opts.pop("laplacian", None)
            summary = smooth_cohort(
                [r.input for r in group], plan.output_dir, **bandwidth, **opts,
                mask=[r.mask for r in group] if surface is None else None, surface=surface,
                outputs=[r.output for r in group], sidecars=[(r.sidecar, r.sidecar_fields) for r in group],
                client=c, resume=resume or k > 0, force=force, progress=progress,
            )
            records.extend(summary.records)
            elapsed += summary.elapsed
            manifest = summary.manifest
    return CohortSummary(records=tuple(records), manifest=manifest, elapsed=elapsed)


def _write_description(plan: BIDSPlan, command, *, force: bool):
    """``OUTPUT_DIR/dataset_description.json``: written on the first run (kept by a rerun, replaced by force)."""
    path = plan.output_dir / DATASET_DESCRIPTION
    if path.is_file() and not force:
        return
    desc = json.loads(json.dumps(plan.description))
    if command:
        desc["GeneratedBy"][0]["Description"] = " ".join(str(c) for c in command)
    text = json.dumps(desc, indent=2) + "\n"
    plan.output_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"), suffix=".json", force=True)

"""Each default is defined once, in the parameter table (core/parameters.py): a core function
called without an option does what the pipeline does with the table's value."""

import inspect

import pytest

from core import (
    export_calculix,
    fe_model,
    fibres,
    hulls,
    interfaces,
    overlaps,
    repair,
    self_intersections,
    smooth,
    tendons,
    tetmesh,
)
from core.dataset import ROLES, SOFT_TISSUE_ROLES
from core.parameters import PARAMETERS, defaults

DEFAULTS = defaults()

#: core function -> {its keyword: the parameter it takes its default from}
KEYWORDS = {
    smooth.taubin_smooth: {
        "lam": "smooth_lambda",
        "mu": "smooth_mu",
        "iterations": "smooth_iterations",
        "keep_volume": "smooth_keep_volume",
        "volume_warning_percent": "smooth_volume_warning",
        "max_volume_change_percent": "smooth_max_volume_change",
        "max_volume_growth_percent": "smooth_max_volume_growth",
    },
    tendons.generate_tendon: {
        "theta_deg": "tendon_theta",
        "row_spacing": "tendon_row_spacing",
        "end_scale": "tendon_end_scale",
        "min_end_width": "tendon_min_end_width",
        "smooth_iterations": "tendon_smooth_iterations",
    },
    tendons.bottom_region: {"theta_deg": "tendon_theta"},
    repair.repair_surface: {
        "close_holes": "close_holes",
        "min_piece_volume": "min_piece_volume",
        "cut_flatness": "cut_flatness",
        "cut_min_area": "cut_min_area",
    },
    self_intersections.remove_self_intersections: {
        "min_edge": "degenerate_min_edge",
        "min_angle_deg": "degenerate_min_angle",
        "close_holes": "close_holes",
        "min_piece_volume": "min_piece_volume",
        "cut_flatness": "cut_flatness",
        "cut_min_area": "cut_min_area",
    },
    self_intersections.clean_degenerate: {"min_edge": "degenerate_min_edge", "min_angle_deg": "degenerate_min_angle"},
    overlaps.remove_overlaps: {"offset": "overlap_offset"},
    hulls.region_hull: {"grow": "hull_grow"},
    hulls.object_hulls: {"grow": "hull_grow"},
    tetmesh.tetrahedralize: {"backend": "tet_backend"},
    tetmesh.tetrahedralize_in_subprocess: {"backend": "tet_backend", "max_tets": "tet_max_count"},
    tetmesh.check_mesh_input: {"max_tets": "tet_max_count"},
    fibres.laplace_fibres: {"smoothing": "fibre_smoothing"},
    fibres.muscle_fibres: {"smoothing": "fibre_smoothing"},
    fibres.fibre_lines: {"count": "fibre_lines"},
    export_calculix.write_inp: {"flavour": "inp_flavour"},
}


class ReadKeys(dict):
    """A parameter dict that remembers which names were read."""

    def __init__(self, values):
        super().__init__(values)
        self.read = set()

    def __getitem__(self, key):
        self.read.add(key)
        return super().__getitem__(key)


def export_parameters_read_by_configure():
    """The export stage's parameters that core.fe_model.configure (the FE model's set-up from the
    table: attachments, fibres, interfaces, materials, the bone step) reads, on a model with every
    kind of part and interface."""
    from tests.core.test_fe_interfaces import columns

    params = ReadKeys(DEFAULTS)
    fe_model.configure(columns(), params)
    for a in ROLES:  # and the kind of interface of every pair of roles
        for b in ROLES:
            interfaces.pair_kind(a, b, params)
    return params.read


@pytest.mark.parametrize("function", KEYWORDS, ids=lambda f: f"{f.__module__}.{f.__name__}")
def test_core_keyword_defaults_are_the_parameter_table(function):
    signature = inspect.signature(function).parameters
    for keyword, parameter in KEYWORDS[function].items():
        assert signature[keyword].default == DEFAULTS[parameter], (keyword, parameter)


def test_the_sizings_are_the_table_1_parameters():
    for role, sizing in (("muscle", tetmesh.MUSCLE_SIZING), ("bone", tetmesh.BONE_SIZING)):
        assert sizing == tetmesh.sizing_from_parameters(role, DEFAULTS)
        for name, value in sizing.as_dict().items():
            assert DEFAULTS[f"{role}_{name}"] == value
    assert tetmesh.sizing_for_role("tendon") == tetmesh.MUSCLE_SIZING
    assert inspect.signature(tetmesh.tetrahedralize).parameters["sizing"].default == tetmesh.MUSCLE_SIZING


def test_every_stage_parameter_is_taken_by_a_core_function():
    """No parameter of a core stage is left without a core keyword that defaults to it (the
    others: worker limits, the label map's, and tetmesh's sizing fields, checked above)."""
    covered = {p for keywords in KEYWORDS.values() for p in keywords.values()} | export_parameters_read_by_configure()
    sizing = {p.name for p in PARAMETERS if p.name.startswith(("muscle_", "bone_"))}
    rest = {p.name for p in PARAMETERS if p.stage not in ("limits", "labelmap")} - covered - sizing
    assert not rest, rest


def test_roles():
    assert set(SOFT_TISSUE_ROLES) == set(ROLES) - {"bone"}

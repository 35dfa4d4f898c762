"""The PointNetVLAD benchmark: areas, layout I/O, evaluation sets and training tuples."""
from .areas import AREAS, OXFORD_TEST_RUNS, Area, area_to_json, find_area, get_area, load_area
from .evaluation_sets import build_evaluation_sets, load_evaluation_sets, save_evaluation_sets
from .layout import (Locations, in_test_region, list_runs, read_locations, read_submap,
                     read_submaps, write_locations, write_submap)
from .tuples import (PROTOCOL_POSITIVE_RADIUS, PROTOCOLS, TrainingSet, TrainingTuple,
                     build_training_tuples, export_minkloc_pickle, export_pointnetvlad_pickle,
                     import_training_pickle)

__all__ = [
    "AREAS", "OXFORD_TEST_RUNS", "Area", "get_area", "area_to_json", "load_area", "find_area",
    "build_evaluation_sets",
    "load_evaluation_sets", "save_evaluation_sets", "Locations", "in_test_region", "list_runs",
    "read_locations", "read_submap", "read_submaps", "write_locations", "write_submap", "PROTOCOLS",
    "PROTOCOL_POSITIVE_RADIUS", "TrainingSet", "TrainingTuple",
    "build_training_tuples", "export_pointnetvlad_pickle", "export_minkloc_pickle",
    "import_training_pickle",
]

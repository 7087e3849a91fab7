"""Storage: OME-TIFF files (snapshots, z stacks, tiled pyramids), the SQLite capture catalog, QuPath export.

The entry point for workflows is `CaptureLibrary` (save a snapshot, a stack, a scan tile; query; export).
Storage takes calibrated values (µm per pixel, stage position in µm) from its caller; it never converts
motor steps itself.
"""

from retroscope.atomic import StorageFullError, atomic_file, write_bytes_atomic
from retroscope.storage.catalog import SORT_KEYS, Catalog, CatalogError, CaptureFile, CaptureRecord, Page
from retroscope.storage.library import (
    ENV_DATA_DIR,
    CaptureLibrary,
    ReconcileReport,
    default_data_dir,
    default_library_root,
)
from retroscope.storage.metadata import (
    CAPTURE_TYPES,
    ImageMeta,
    ObjectiveInfo,
    PlaneInfo,
    SlideInfo,
    StagePosition,
)
from retroscope.storage.ometiff import OmeTiffInfo, read_ome_tiff, write_ome_tiff
from retroscope.storage.qupath import ExportError, export_qupath_project

__all__ = [
    "StorageFullError", "atomic_file", "write_bytes_atomic",
    "SORT_KEYS", "Catalog", "CatalogError", "CaptureFile", "CaptureRecord", "Page",
    "ENV_DATA_DIR", "CaptureLibrary", "ReconcileReport", "default_data_dir", "default_library_root",
    "CAPTURE_TYPES", "ImageMeta", "ObjectiveInfo", "PlaneInfo", "SlideInfo", "StagePosition",
    "OmeTiffInfo", "read_ome_tiff", "write_ome_tiff",
    "ExportError", "export_qupath_project",
]

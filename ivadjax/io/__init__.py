"""Data in and out: image folders (OpenCV); MCAP logs (read, write, inspect); voraus-AD."""

__all__: list[str] = []

# Image folders and the MVTec AD layout.
from ivadjax.io._images import (  # noqa: E402
    IMAGE_EXTENSIONS,
    FolderImage,
    ImageFolderLayout,
    list_images,
    read_image,
    read_images,
    read_mask,
    scan_mvtec_layout,
    write_image,
)

__all__ += [
    "IMAGE_EXTENSIONS",
    "FolderImage",
    "ImageFolderLayout",
    "list_images",
    "read_image",
    "read_images",
    "read_mask",
    "scan_mvtec_layout",
    "write_image",
]

# MCAP recordings: topics, reading into Episodes, writing for Foxglove.
from ivadjax.io._mcap_read import read_mcap  # noqa: E402
from ivadjax.io._mcap_scan import (MCAPError, TopicInfo, bag_metadata_counts,  # noqa: E402
                                   mcap_topics)
from ivadjax.io._mcap_write import write_mcap, written_spec  # noqa: E402
from ivadjax.io._spec import RecordingSpec, Signal, load_spec, spec_from_dict  # noqa: E402
from ivadjax.io._voraus import load_voraus  # noqa: E402

__all__ += [
    "MCAPError",
    "TopicInfo",
    "mcap_topics",
    "bag_metadata_counts",
    "read_mcap",
    "write_mcap",
    "written_spec",
    "RecordingSpec",
    "Signal",
    "load_spec",
    "spec_from_dict",
    "load_voraus",
]

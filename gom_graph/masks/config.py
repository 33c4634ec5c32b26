"""The ``masks`` config section and the list of mask-source modules.

Importing the source modules below fills ``registry.MASK_SOURCES``; the section then gets one
sub-section per source that registered a config type (``masks.geometric``). A new mask source
is one module plus one line in the import below.
"""

from __future__ import annotations

from dataclasses import field
from pathlib import Path

from gom_graph.masks import auto, dataset, folder, geometric  # noqa: F401  (fill MASK_SOURCES)
from gom_graph.masks.categorise import CategoriseConfig
from gom_graph.registry import MASK_SOURCES, stage_config

MaskConfig = stage_config(
    "MaskConfig", __name__,
    """Where the instance masks come from, and how unlabelled objects get their prompt.

    Fields: ``source`` (mask source in ``MASK_SOURCES``: auto, dataset, geometric, folder),
    ``folder`` (the folder of the ``folder`` source, also ``--masks DIR``), ``prompt``, one
    settings section per source with a config type (``geometric``) and ``categorise``.""",
    MASK_SOURCES,
    head=[("source", str, field(default="auto", metadata={
              "doc": "Mask source in MASK_SOURCES: auto (dataset masks where they exist, else "
                     "geometric), dataset, geometric, folder."})),
          ("folder", Path | None, field(default=None, metadata={
              "doc": "The folder of the folder source (instance PNGs + labels.json, "
                     "docs/formats.md)."})),
          ("prompt", str | None, field(default=None, metadata={
              "doc": "None: labels where the masks have them, else the prior's choice; "
                     "\"auto\": the prior chooses for every object; any other text: that "
                     "prompt for every object."}))],
    tail=[("categorise", CategoriseConfig, field(default_factory=CategoriseConfig, metadata={
              "doc": "Settings of the category choice (prompt None or auto)."}))],
    frozen=True)

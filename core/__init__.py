"""ClearField's perception and planning core: blood masks, age maps and suction paths.

Pure numpy/OpenCV: arrays and parameter objects in, arrays out; no I/O, and no
import of `sim`, `app` or any robot, web or GUI library.

Conventions:
    Pixel coordinates are (row, col) everywhere, with row 0 at the top of the image.
    Optical flow is the exception that proves it: a (h, w, 2) field holds (dx, dy),
    motion along columns then rows, as OpenCV writes it.
    Units and frames are in names: `_px`, `_mm`, `_s`, `T_base_camera`.
"""

from core.metrics import iou as iou
from core.pipeline import FrameResult as FrameResult
from core.pipeline import Pipeline as Pipeline
from core.pipeline import PipelineConfig as PipelineConfig

"""What the fence sees: the annotated view, a video file of it, a live web page, metrics.

Imported only when `telemetry.video` or `telemetry.web` is set, so a pipeline without views
loads none of this (nor cv2 for it). Nothing here runs on the control thread but
`Views.publish`, which only stores the newest result and wakes the view thread.
"""

from fencekit.views.hub import Views

__all__ = ["Views"]

"""What the fence sees: the annotated view, a video file of it, a live web page, metrics,
and progress on a terminal.

Imported only when asked for (`telemetry.video`, `telemetry.web`, a progress bar on a
terminal), so a pipeline without views loads none of it, nor cv2 for it. Nothing here runs
on the control thread but `Views.publish` (fencekit.views.hub), which only stores the
newest result and wakes the view thread.
"""

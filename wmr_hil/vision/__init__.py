"""Image processing on camera frames: target point detection, identification and tracking.

Dots, in reading order (``targets.DotTargetDetector`` puts them together):

    dot_blobs           what counts as a dot and where its centre is: settings, dark level, gates,
                        the weighted centroid (shared by the two below)
    dot_detection       detect_dots: every dot of a frame
    dot_measurement     dots_near: known dots in windows around their predictions; dots_near_reference
                        beside the compiled path (dots_kernel, numba)
    dot_identification  identify_dots: which dot is which taught point (the planar-motion model)
    dot_tracking        DotTracker: the taught ids kept frame after frame

Markers: ``aruco``. Between detections: ``klt``. Points off the planar homography: ``outliers``. Frames
to published points: ``targets``. Intrinsics from views of a board: ``calibration``.
"""

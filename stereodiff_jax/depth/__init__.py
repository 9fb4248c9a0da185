"""Depth in metres, coloured point clouds and the rectification check (NumPy + OpenCV, no JAX).

    calibration    StereoCalibration; read_calibration (Middlebury / ETH3D calib.txt, KITTI
                   calib_cam_to_cam.txt and per-frame calib, plain `fx fy cx cy baseline`)
    pointcloud     disparity_to_depth, depth_to_points, write_ply (binary, x y z red green blue)
    rectification  vertical_offset (is the pair rectified?), rectify_pair (OpenCV stereoRectify)

    from stereodiff_jax import depth
    calib = depth.read_calibration("calib.txt")
    z = depth.disparity_to_depth(pred.refined, calib)              # [H, W] metres, inf = none
    points, colors = depth.depth_to_points(z, calib, left_uint8)   # [N, 3] m, [N, 3] uint8
    depth.write_ply("cloud.ply", points, colors)
    print(depth.vertical_offset(left_uint8, right_uint8).message())
"""

from stereodiff_jax.depth.calibration import (  # noqa: F401
    CalibrationError,
    CameraPair,
    StereoCalibration,
    calibration_from_options,
    match_image_size,
    parse_calibration,
    parse_kitti,
    parse_middlebury,
    parse_plain,
    read_calibration,
)
from stereodiff_jax.depth.pointcloud import (  # noqa: F401
    PLY_VERTEX,
    depth_to_points,
    disparity_to_depth,
    encode_ply,
    point_mask,
    write_depth_outputs,
    write_ply,
)
from stereodiff_jax.depth.rectification import (  # noqa: F401
    RECTIFIED_TOLERANCE_PX,
    VerticalOffset,
    matched_points,
    rectify_pair,
    vertical_offset,
)

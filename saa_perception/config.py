"""Configuration of the LIDAR perception chain (segmentation, intruder detection, LIDAR-camera fusion, calibration).

Defaults are the thesis parameter set where the thesis gives one (segmentation: 1 m voxels, 4 octree divisions,
residual 0.0005, normal alignment 0.97, planarity 0.2, 50 points per region); every other default says in its
description where it comes from. The tree is strict (unknown keys raise) and frozen; load it from a mapping read by
the CLI (``PerceptionConfig.model_validate(yaml.safe_load(...))``).

Also holds the root of this package's perception errors, :class:`PerceptionError`.
"""

from __future__ import annotations

import math

from pydantic import Field, model_validator

from hw.config_base import StrictConfig
from hw.errors import SaaError

__all__ = [
    "CalibrationConfig",
    "CameraConfirmConfig",
    "DetectionConfig",
    "FusionConfig",
    "PerceptionConfig",
    "PerceptionError",
    "SegmentationConfig",
]


class PerceptionError(SaaError, ValueError):
    """Bad input to a perception algorithm (empty or non-finite cloud, wrong image size, inconsistent calibration)."""


_Strict = StrictConfig  # extra keys forbidden, frozen, floats finite


class SegmentationConfig(_Strict):
    """Voxel/octree region-growing plane segmentation (thesis section 3.1, after Vo et al. 2015)."""

    voxel_size_m: float = Field(1.0, gt=0, description="edge of the level-0 voxels (thesis: 1 m)")
    max_divisions: int = Field(4, ge=0, le=8, description="octree subdivisions of a non-planar voxel (thesis: 4)")
    residual_threshold_m2: float = Field(
        0.0005,
        gt=0,
        description="plane residual above which a voxel is subdivided and below which a voxel may seed growth (thesis:"
        " 0.0005); residual = smallest eigenvalue of the voxel's point covariance = mean squared point-plane distance",
    )
    normal_alignment: float = Field(0.97, gt=0, le=1, description="min |n_seed . n_neighbour| to grow (thesis: 0.97)")
    planarity_m: float = Field(
        0.2,
        gt=0,
        description="point-to-plane distance (m) within which a point counts as lying on a region's plane, used by the"
        " planarity test and the boundary refinement (thesis: 0.2)",
    )
    planar_inlier_fraction: float = Field(
        0.8,
        gt=0,
        le=1,
        description="fraction of a region's points within planarity_m for it to be planar (our choice; KITTI road"
        " surfaces reach 0.89-0.96 over 60 m)",
    )
    min_region_points: int = Field(50, ge=1, description="regions with fewer points are dissolved (thesis: 50)")
    min_leaf_points: int = Field(3, ge=3, description="points needed to fit a plane in a voxel (3 define one)")
    min_split_points: int = Field(6, ge=3, description="a voxel is subdivided only if it holds this many points")
    min_spread_ratio: float = Field(
        1e-3,
        ge=0,
        lt=1,
        description="middle/largest covariance eigenvalue below which the voxel's points are collinear (a single"
        " scan line) and its normal undefined: such a voxel takes no part in growing (our addition: sparse beams)",
    )

    @model_validator(mode="after")
    def _split_vs_leaf(self):
        if self.min_split_points < self.min_leaf_points:
            raise ValueError("min_split_points must be >= min_leaf_points")
        return self


class DetectionConfig(_Strict):
    """Intruder detection in one scan: remove the static world, cluster the rest, keep drone-sized clusters."""

    min_range_m: float = Field(1.0, ge=0, description="points nearer than this (own airframe, propellers) are dropped")
    max_range_m: float = Field(
        15.0,
        gt=0,
        description="clusters beyond this range are not reported: the VLP-16 model's Pd of the largest target is"
        " about 0.2 at 12 m (thesis: consistent detection to 6.5 m only), while static clutter grows with range",
    )
    segment_range_m: float = Field(
        30.0, gt=0, description="only points within this range are segmented (planes further out touch no candidate)"
    )
    ground_tilt_deg: float = Field(15.0, gt=0, lt=90, description="max tilt of a plane's normal from up to be ground")
    ground_clearance_m: float = Field(
        0.3, ge=0, description="points less than this above the ground plane belong to the ground"
    )
    fallback_ground_percentile: float = Field(
        2.0,
        ge=0,
        le=50,
        description="when segmentation finds no ground plane: ground height = this percentile of world z of the"
        " points within segment_range_m, if at least 50 points wider than a drone lie there",
    )
    min_height_above_ground_m: float = Field(
        0.5, ge=0, description="a cluster's lowest point must be this far above the ground (bushes, bins, kerbs are not)"
    )
    static_plane_min_extent_m: float = Field(
        1.2, gt=0, description="planar regions larger than this (walls, roofs) are static structure, not a drone"
    )
    map_radius_m: float = Field(0.3, gt=0, description="a point within this of a static-map point is explained by it")
    map_explained_fraction: float = Field(
        0.5, gt=0, le=1, description="a cluster with this fraction of points explained by the map is static"
    )
    cluster_radius_m: float = Field(0.5, gt=0, description="min linking distance of two points of one cluster")
    cluster_radius_per_m: float = Field(
        math.tan(math.radians(2.0)) * 1.5,
        ge=0,
        description="linking distance grows with range by this (m per m): 1.5x the VLP-16's 2 deg beam spacing, so a"
        " pole or trunk hit by consecutive beams stays one cluster",
    )
    min_cluster_points: int = Field(
        5, ge=1, description="fewest points of a reported cluster (k = 5, as the VLP-16 detection model assumes)"
    )
    max_extent_m: float = Field(1.0, gt=0, description="largest horizontal size of a drone-sized cluster")
    max_height_m: float = Field(0.6, gt=0, description="largest vertical size of a drone-sized cluster")
    memory_voxel_m: float = Field(0.4, gt=0, description="voxel of the world-frame memory of static structure")
    memory_scans: int = Field(
        30, ge=0, description="scans a voxel seen as part of static structure (plane, large cluster) is remembered"
    )
    memory_overlap_fraction: float = Field(
        0.3, gt=0, le=1, description="a cluster with this fraction of points in remembered static voxels is static"
    )
    confirm_scans: int = Field(
        2,
        ge=1,
        le=2,
        description="2: report a candidate only if the previous scan had one within confirm_gate_m (suppresses"
        " one-scan clutter at the price of one scan of latency and Pd squared for a fleeting target); 1: every scan"
        " on its own (the tracker's M-of-N confirmation does the rest)",
    )
    confirm_gate_m: float = Field(1.5, gt=0, description="largest move of a candidate between two scans (15 m/s at 10 Hz)")
    confirm_window_scans: int = Field(
        3, ge=1, le=10,
        description="confirm_scans 2: the candidate that confirms may be in any of this many previous scans (the gate "
        "grows by confirm_gate_m per scan elapsed); 1: the previous scan only (until session 29). An intruder at "
        "8-12 m is crossed by one beam in one sweep and by none in the next, and the previous scan alone dropped "
        "those hits: a head-on Phantom 4 hit in the sweeps at 11.0, 10.6, 9.3, 8.4 and 8.0 m was reported at 10.6 "
        "and 8.0 m only. 3 against 1: saa-eval --sensing lidar, 100 encounters seed 7, predictive: envelope NMACs "
        "8 -> 5 of 70 (13, 14, 28 fixed, none new), all NMACs 30 -> 23, LoWC 50 -> 43, return p95 9.9 -> 10.4 s "
        "(the field's 11.9), dev p95 7.36 -> 7.50 m (7.63); KITTI's 10 street scans no false detection with either; "
        "two simulated 40 s city flights no false detection with either, detected when visible at 7-10 m 0.62 -> "
        "0.88 and 0.87 -> 0.96. confirm_scans 1 instead: 5 envelope NMACs too but dev p95 8.11 m, and 6 false "
        "detections in the KITTI scans",
    )
    range_sigma_m: float = Field(0.03, ge=0, description="1-sigma range noise (VLP-16 datasheet)")
    azimuth_sigma_rad: float = Field(
        math.radians(0.2) / math.sqrt(12.0), ge=0, description="azimuth quantisation (0.2 deg step, uniform)"
    )
    elevation_sigma_rad: float = Field(
        math.radians(2.0) / math.sqrt(12.0),
        ge=0,
        description="the target's centre lies anywhere between two beams 2 deg apart (uniform)",
    )
    centroid_sigma_m: float = Field(
        0.1, ge=0, description="offset of the visible points' centroid from the target's centre (half a Phantom span)"
    )

    @model_validator(mode="after")
    def _ranges(self):
        if self.min_range_m >= self.max_range_m:
            raise ValueError("min_range_m must be below max_range_m")
        if self.segment_range_m < self.max_range_m + self.max_extent_m:
            raise ValueError("segment_range_m must cover max_range_m + max_extent_m (the candidates' planes)")
        return self


class FusionConfig(_Strict):
    """LIDAR-to-image projection."""

    min_depth_m: float = Field(0.5, gt=0, description="points nearer to the camera than this are not projected")
    max_incidence_deg: float = Field(
        80.0,
        gt=0,
        lt=90,
        description="points further than this off the optical axis are not projected (a distortion polynomial folds"
        " back beyond the calibrated field and would put them in the image)",
    )
    box_margin_px: int = Field(4, ge=0, description="margin added around a projected detection box")


class CameraConfirmConfig(_Strict):
    """Camera confirmation of a LIDAR detection (:mod:`saa_perception.camera_confirm`): the detection's box is
    projected into the camera frame nearest in time; a compact blob, unlike the image one drone size away and unlike
    its own surroundings, must lie wholly inside it.

    Sizes marked "x size" are in units of what the detection's (ungrown) extent spans in the image at its depth (the
    larger of its diagonal width and its height, at least min_drone_size_m). Figures quoted come from ``saa bench
    camera`` on the real street image (a Phantom 4 drawn in, dark and light grey, 4-15 m, dt 0 and 17 ms; screening
    runs of 40-60 boxes per range, mostly at the 720p webcam's scale) and from the simulated-city false rate of
    tests/test_camera_confirm.py; the module docstring has the final table."""

    max_time_offset_s: float = Field(
        0.1,
        gt=0,
        le=1.0,
        description="largest |t_frame - t_detection| (s): half the period of the simulator's 5 Hz camera, so every"
        " detection has a frame; a 30 Hz webcam is always within 17 ms",
    )
    max_target_speed_mps: float = Field(
        8.0,
        ge=0,
        description="the box grows by this times |t_frame - t_detection| on every side (m): where the intruder can"
        " have moved between the scan and the frame (8 m/s: the simulator's fastest route speed)",
    )
    box_sigma: float = Field(
        2.0, ge=0, description="the box also grows by this many 1-sigma of the detection's world covariance per axis"
    )
    contrast_threshold: float = Field(
        20.0,
        gt=0,
        description="CIELAB distance (OpenCV 8-bit scale, about 1 unit per Delta E in lightness) above which a pixel"
        " differs from a background colour, in the candidate and the verification test. A dark grey drone (40) over"
        " asphalt (70-80) stands about 34 above it, nearer to its darkest pixels: the contrast alone (drawn image"
        " against the same image without the drone) passes 98 % of the dark drones at 20, 69 % at 30 (the former"
        " value). 25 in the verification confirmed a fifth fewer than 20; 15 in the candidate test fewer drones and"
        " more false boxes",
    )
    min_drone_size_m: float = Field(
        0.5,
        gt=0,
        description="the length unit (x size) is at least this (m) at the detection's depth: a few LIDAR points"
        " under-state a drone's size (a 0.28 m extent on the simulator's 0.5 m-diagonal intruder), and a drone larger"
        " than the candidate offset matches its own pixels and is cut into pieces. 0.5 m = a Phantom 4's diagonal"
        " box (0.35 x 0.35 m)",
    )
    local_offset: float = Field(
        1.0,
        gt=0,
        le=3,
        description="candidate test: a box pixel is a candidate when it is farther than contrast_threshold from the"
        " 8 pixels this far away (x size) in the compass directions and the 2 along its local structure direction."
        " 1 x size reaches past the drone from any of its pixels; 0.75 moved the rates by about 1 %",
    )
    candidate_median: float = Field(
        0.15,
        ge=0,
        le=1,
        description="candidate test: the 8 compass pixels come from the crop median-filtered over this window (x"
        " size), so that a pole or a dead image line exactly one offset away does not cut the drone in pieces (a"
        " line in the box still finds itself along its own direction, unfiltered). 0.15 confirmed 2 % more dark"
        " drones than 0 at the same false rate; 0.3 raised the false rate by a third",
    )
    annulus_gap: float = Field(
        0.1, ge=0, le=1, description="verification: the annulus starts this far (x size) outside the blob's box (blur)"
    )
    annulus_width: float = Field(
        1.0,
        gt=0,
        le=3,
        description="verification: annulus width (x size) around the blob's box, the blob's own background. It does"
        " not grow with the motion allowance (the former ring, half the grown box, halved the true rate at dt 17"
        " ms). 0.75 confirmed up to 4 % more light drones with 1.1-1.5 x the false boxes",
    )
    annulus_median: float = Field(
        0.3,
        ge=0,
        le=1,
        description="verification: the annulus is median-filtered over this window (x size) first, so that a pole, a"
        " wire, a lamp arm or a dead image line passing the drone does not hide it; 0.5 confirmed 8 % more dark"
        " drones with 4 x the false boxes (texture extremes go too)",
    )
    background_samples: int = Field(
        2048, ge=16, description="annulus pixels (evenly strided) kept as the verification's background colours"
    )
    min_ring_pixels: int = Field(
        40, ge=8, description="fewer background pixels than this in the image (box or blob at a corner): no decision"
    )
    window_penalty: float = Field(
        8.0,
        ge=0,
        description="verification threshold rise (Lab units) per doubling of the window's drone-sized positions"
        " (grown box area / extent area) beyond window_reference: a larger window holds more chances of a distinct"
        " compact object (a distant tree crown, a traffic light). Without it the simulated-city false rate was 4-5 %"
        " of 114 boxes, nearly all in the 5 Hz camera's dt 0.05-0.09 s windows (70-240 positions); with 8 it is 0-1 %."
        " 16 took the real street's full-resolution false rate at 17 ms from 2.5 to 1.7 % and lost a quarter of its"
        " dark drones there",
    )
    window_reference: float = Field(
        12.0,
        gt=0,
        description="window positions up to which the verification threshold is contrast_threshold: a frame taken"
        " with the scan has 5-14 on the real street (the detection's 2-sigma growth), one 17 ms later 10-25. 12"
        " rather than 16 took the full-resolution false rate at 17 ms from 3.4 to 2.9 % and its dark drones from 86"
        " to 82 % (300 boxes per range); 8 lost a fifth of them",
    )
    min_blob_px: int = Field(
        4, ge=1, description="fewest foreground pixels of the blob (a Phantom at 15 m is about 10 x 3 px at 640 px)"
    )
    min_blob_fraction: float = Field(
        0.12,
        ge=0,
        le=1,
        description="the blob, and its pixels unlike the annulus, must hold this fraction of the pixel area the"
        " detection's extent projects to (diagonal width x height); min_blob_px is the floor. A side-on Phantom 4"
        " covers 25-28 % of it and less of it stands out against asphalt: with the contrast alone 0.25 (the former"
        " value) passed 69 % of the dark drones, 0.10 94 %. 0.15 confirmed 10-16 % fewer dark drones than 0.10",
    )
    max_elongation: float = Field(
        6.0,
        ge=1,
        description="largest sqrt of the ratio of the blob's principal second moments: a drawn Phantom 4 is 1.2-1.8, a"
        " side-on 0.30 x 0.083 m Mavic body 3.6, the simulator's 0.35 x 0.09 m intruder seen along its diagonal 5.0;"
        " a cut piece of a road line or a pole is 10 and more. 4 cut the real street's false boxes to a third but"
        " rejects flat airframes",
    )
    max_height_ratio: float = Field(
        1.5,
        gt=0,
        description="largest blob height / width: a multirotor is wider than tall side-on and about square from"
        " below; a traffic-light head, a lamp post's top or a tree trunk is taller. Before the window penalty it"
        " halved the simulated-city false boxes (9.6 -> 4.4 %)",
    )
    max_object_m: float = Field(
        1.0,
        gt=0,
        description="the blob's width and height may not exceed what this size (m) spans at the detection's depth"
        " (+2 px): a compact object larger than any drone (a distant tree or roof seen through the box) is not it;"
        " 1 m = the detector's max_extent_m",
    )


class CalibrationConfig(_Strict):
    """Chessboard camera calibration."""

    model: str = Field("standard", pattern="^(standard|rational|fisheye)$", description="OpenCV distortion model")
    detector: str = Field(
        "sb",
        pattern="^(sb|classic)$",
        description="sb = findChessboardCornersSB (accurate, about 1 s per 1920x1200 image); classic ="
        " findChessboardCorners + cornerSubPix",
    )
    subpix_window_px: int = Field(
        15, ge=2, description="half-window of cornerSubPix (classic detector; 15 gave 0.257 px on the shared photos, 5 gave 0.42)"
    )
    linear_tolerance: float = Field(
        0.02, gt=0, description="relative deviation from the linear fit that ends the linear region (Fig 5.6)"
    )


class PerceptionConfig(_Strict):
    """The perception config tree."""

    segmentation: SegmentationConfig = SegmentationConfig()
    detection: DetectionConfig = DetectionConfig()
    fusion: FusionConfig = FusionConfig()
    camera_confirm: CameraConfirmConfig = CameraConfirmConfig()
    calibration: CalibrationConfig = CalibrationConfig()

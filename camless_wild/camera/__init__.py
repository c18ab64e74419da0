"""The camera of a video, found from its own frames, and the cameras of a run (docs/method.md 2b-2d).

Below data/: it works on frames (JPEG bytes and segments), never on shards; the ingest stage that calls it is
data/camera_stage.py. Modules, from the bottom up:
- colmap.py: pycolmap, loaded quietly; the work folders of its databases.
- feature_store.py: the frames of one video in one COLMAP database (features and matches computed once).
- sfm.py: one mapping of a set of frames, each in a new process, ended by the final fits (f, principal point, k1).
- lens.py: the camera model, pinhole or radial (k1): distortion, undistortion maps.
- calib_windows.py: the windows of a video that turn; calib_lens.py: the lens a set of fits shows;
  calib_long.py: the long reconstruction of gentle driving; calib_rule.py: when the answer is determined.
- selfcalib.py: the self-calibration of one video (windows, then the long reconstruction).
- video_cameras.py: the cameras of a run (each video's K, the pooled K of undetermined videos).
"""

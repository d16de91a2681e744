"""File formats and loaders: the contracts between the simulator, lifting, training,
evaluation and the viewer.

- ``episode.py``     one recorded episode (video, depth, segmentation, poses, actions) + the dataset manifest
- ``pointcloud.py``  a dynamic point cloud (the output of lifting, the input of stage 1)
- ``results.py``     evaluation rollouts and the predictions made along them
- ``stage1.py``      stage-1 samples from lifted clouds (index, batches, statistics, the R / R+H sampler)
- ``stage2.py``      stage-2 samples from labeled demos (q_{t-1}, the next c actions, statistics)
- ``split.py``       what both share: the episode-level train/val split, per-axis statistics, a frame cache

Every file is an ``.npz`` with JSON metadata, written atomically and read
without pickle (``datasets/npz.py``).
"""
from .episode import Episode, EpisodeError, load_episode, read_manifest, save_episode, write_manifest
from .pointcloud import DynamicPointCloud, PointCloudError, load_pointcloud, save_pointcloud
from .results import ResultsError, load_predictions, save_predictions

__all__ = ["Episode", "EpisodeError", "load_episode", "read_manifest", "save_episode", "write_manifest",
           "DynamicPointCloud", "PointCloudError", "load_pointcloud", "save_pointcloud", "ResultsError",
           "load_predictions", "save_predictions"]

"""Data layers: the procedural driving world, KITTI raw/odometry and TuSimple lane labels."""

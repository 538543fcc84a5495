"""Reading and writing the file formats of KITTI, KITTI raw and the Gazebo layout."""

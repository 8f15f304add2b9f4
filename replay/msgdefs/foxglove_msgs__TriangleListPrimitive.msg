# Triangles: points indexed by triples of indices (or consecutive triples when indices is empty)
geometry_msgs/Pose pose
geometry_msgs/Point[] points
foxglove_msgs/Color color
foxglove_msgs/Color[] colors
uint32[] indices

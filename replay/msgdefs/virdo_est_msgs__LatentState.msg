# virdo-est: the shape estimate's latent state for one frame
# header.stamp: the frame's stamp; header.frame_id: the object frame the shape is expressed in
std_msgs/Header header
# index of the frame in the replay (0-based)
uint32 frame_index
# latent contact feature c (k values) and its covariance, row-major k x k
uint32 dim
float64[] latent
float64[] latent_covariance
# solver outcome: status name, flagged (estimate not trusted), reason, final residual (m), iterations
string status
bool flagged
string reason
float64 residual
uint32 iterations
# deflection of the tool tip (m, object frame) and the largest vertex deflection (m)
geometry_msgs/Vector3 tip_deflection
float64 max_deflection

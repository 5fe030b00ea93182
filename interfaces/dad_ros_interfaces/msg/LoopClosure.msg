# One verified loop closure between two keyframes (a pose-graph edge), published by vpr_node.
#
# Frames and conventions (the same as dad_ros.verify.edge.LoopEdge):
#   t_match_query.pose is T_match_query, the pose of the QUERY keyframe's base frame expressed
#   in the MATCH keyframe's base frame: X_match = T_match_query * X_query, metres. The base
#   frame is header.frame_id (vpr_node's base_frame parameter, e.g. base_link).
#   t_match_query.covariance is row-major 6x6 over delta = (x, y, z, rx, ry, rz) with
#   T_true = T_match_query * Exp(delta): a right perturbation in the query's base frame,
#   translation first (REP 103 order). GTSAM's Pose3 tangent is rotation first: swap the 3x3
#   blocks. A back end that wants the match in the query frame uses inv(T_match_query).

# Layout version of this message; vpr_node writes VERSION.
uint16 VERSION=1
uint16 version

# stamp: the query keyframe's stamp; frame_id: the base frame both poses are in.
std_msgs/Header header

# Exact sensor stamps (RGB image header stamps) of the two keyframes.
builtin_interfaces/Time query_stamp
builtin_interfaces/Time match_stamp

# Keyframe ids in the dad_ros map (ids only grow, across sessions; -1: not stored).
int64 query_id
int64 match_id

# Which robot and which map session each keyframe came from ('' : this node's robot).
string query_robot
string match_robot
int64 query_session
int64 match_session

geometry_msgs/PoseWithCovariance t_match_query

# Verification evidence: inlier and tentative feature matches, retrieval score (cosine
# similarity of the global descriptors), reprojection RMS of the inliers (pixels).
uint32 inliers
uint32 matches
float64 score
float64 rms

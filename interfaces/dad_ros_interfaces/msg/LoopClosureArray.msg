# The loop closures found for one query keyframe (or returned by get_loop_closures).
# header.stamp: the query stamp (the latest query stamp for a service answer);
# header.frame_id: the base frame of every t_match_query.
std_msgs/Header header
LoopClosure[] loop_closures

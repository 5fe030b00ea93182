"""Setting names the CLI offers before anything heavy is imported (no torch here)."""

#: 'relative': affine-invariant inverse depth (ReLU head); 'metric': metres (sigmoid head).
KINDS = ('relative', 'metric')
#: Topic `dad_ros depth --bag` adds unless told otherwise.
DEFAULT_DEPTH_TOPIC = '/dav2/depth'

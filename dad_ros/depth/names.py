"""Setting names the CLI offers before anything heavy is imported (no torch here)."""

#: 'relative': affine-invariant inverse depth (ReLU head); 'metric': metres (sigmoid head).
KINDS = ('relative', 'metric')
#: 'fp32' is the reference; 'bf16' runs under autocast (about 2e-2 relative error, see
#: docs/depth.md); 'auto' is bf16 on a CUDA GPU that supports it, else fp32.
PRECISIONS = ('fp32', 'bf16', 'auto')
#: Topic `dad_ros depth --bag` adds unless told otherwise.
DEFAULT_DEPTH_TOPIC = '/dav2/depth'

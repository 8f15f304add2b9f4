# The public names of replay.simulate, for editors and type checkers; replay/simulate/__init__.py attaches them
# lazily from this file (lazy_loader.attach_stub: only `from .module import name` lines count).
from .config import FORMATS as FORMATS
from .config import GRAVITY as GRAVITY
from .config import CameraConfig as CameraConfig
from .config import FrameNames as FrameNames
from .config import FTConfig as FTConfig
from .config import LoadConfig as LoadConfig
from .config import LogFormat as LogFormat
from .config import RigConfig as RigConfig
from .config import RobustnessConfig as RobustnessConfig
from .config import SessionConfig as SessionConfig
from .config import SessionInfo as SessionInfo
from .config import SimulationError as SimulationError
from .config import TopicConfig as TopicConfig
from .messages import encode_compressed_depth as encode_compressed_depth
from .session import simulate_session as simulate_session
from .truth import find_truth as find_truth
from .truth import read_truth as read_truth
from .truth import truth_path_for as truth_path_for
from .truth import write_truth as write_truth

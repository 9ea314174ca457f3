"""The scanner rig (thesis 2.1; SPEC 1; docs/SCANNER.md): the serial protocol, the host
client, the virtual scanner on a pseudo-terminal and its range-image renderer. Host side
(numpy, pyserial); the stage that captures a specimen is :func:`fowljax.scan.capture.scan_mesh`."""

from .client import CapturedView as CapturedView
from .client import ClientStats as ClientStats
from .client import ScannerClient as ScannerClient
from .protocol import PROTOCOL_VERSION as PROTOCOL_VERSION
from .protocol import FrameError as FrameError
from .protocol import FrameType as FrameType
from .protocol import ProtocolVersionError as ProtocolVersionError
from .protocol import ScannerDeviceError as ScannerDeviceError
from .protocol import ScannerDisconnected as ScannerDisconnected
from .protocol import ScannerError as ScannerError
from .protocol import ScannerProtocolError as ScannerProtocolError
from .protocol import ScannerTimeout as ScannerTimeout
from .protocol import UnexpectedReplyError as UnexpectedReplyError
from .protocol import UnknownFrameError as UnknownFrameError
from .render import Camera as Camera
from .render import Rig as Rig
from .render import render_range as render_range
from .render import rig_for_mesh as rig_for_mesh
from .render import turntable_pose as turntable_pose
from .render import view_poses as view_poses
from .virtual import Faults as Faults
from .virtual import VirtualScanner as VirtualScanner

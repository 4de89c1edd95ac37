"""ctypes binding to the OpenHaptics HD API (``libHD.so``): the calls pd_teleop uses.

Loaded once per process by ``load(path)``: ``path``, else ``$PD_TELEOP_HD_LIBRARY``, else
``libHD.so`` from the loader's search path (OpenHaptics installs it in ``/usr/lib``). Every
function gets its ``argtypes`` and ``restype``; a library that is missing, or lacks one of
the functions, is an ``HDLibraryError`` naming what was looked for.

Types and values are those of ``HD/hdDefines.h``: ``HHD``, ``HDenum`` and ``HDerror`` are
``unsigned int``; ``hdGetError`` returns the struct ``HDErrorInfo`` by value; the scheduler
callback is ``HDCallbackCode (*)(void *)``; ``hdInitDevice`` returns ``HD_INVALID_HANDLE``
(0xFFFFFFFF) on failure.
"""
import ctypes
import ctypes.util
import os

HHD = ctypes.c_uint
HDenum = ctypes.c_uint
HDerror = ctypes.c_uint
HDCallbackCode = ctypes.c_uint
HDSchedulerHandle = ctypes.c_ulong
HDCallback = ctypes.CFUNCTYPE(HDCallbackCode, ctypes.c_void_p)


class HDErrorInfo(ctypes.Structure):
    _fields_ = [('errorCode', HDerror), ('internalErrorCode', ctypes.c_int), ('hHD', HHD)]


HD_SUCCESS = 0x0000
HD_INVALID_HANDLE = 0xFFFFFFFF
HD_CALLBACK_DONE = 0
HD_CALLBACK_CONTINUE = 1
HD_MAX_SCHEDULER_PRIORITY = 65535
HD_CURRENT_TRANSFORM = 0x2052
HD_CURRENT_JOINT_ANGLES = 0x2100
HD_CURRENT_GIMBAL_ANGLES = 0x2150
HD_CURRENT_JOINT_TORQUE = 0x2703
HD_CURRENT_GIMBAL_TORQUE = 0x2704
HD_UPDATE_RATE = 0x2600
HD_FORCE_OUTPUT = 0x4000
HD_CALIBRATION_OK = 0x5000
HD_CALIBRATION_NEEDS_UPDATE = 0x5001
HD_CALIBRATION_NEEDS_MANUAL_INPUT = 0x5002
HD_CALIBRATION_ENCODER_RESET = 1
HD_CALIBRATION_AUTO = 2
HD_CALIBRATION_INKWELL = 4

ENV = 'PD_TELEOP_HD_LIBRARY'

_P = ctypes.POINTER(ctypes.c_double)
#: name -> (restype, argtypes) of every call used
SIGNATURES = {
    'hdInitDevice': (HHD, [ctypes.c_char_p]),
    'hdDisableDevice': (None, [HHD]),
    'hdMakeCurrentDevice': (None, [HHD]),
    'hdGetCurrentDevice': (HHD, []),
    'hdBeginFrame': (None, [HHD]),
    'hdEndFrame': (None, [HHD]),
    'hdGetError': (HDErrorInfo, []),
    'hdGetErrorString': (ctypes.c_char_p, [HDerror]),
    'hdEnable': (None, [HDenum]),
    'hdDisable': (None, [HDenum]),
    'hdIsEnabled': (ctypes.c_ubyte, [HDenum]),
    'hdGetDoublev': (None, [HDenum, _P]),
    'hdSetDoublev': (None, [HDenum, _P]),
    'hdCheckCalibration': (ctypes.c_int, []),
    'hdUpdateCalibration': (None, [ctypes.c_int]),
    'hdStartScheduler': (None, []),
    'hdStopScheduler': (None, []),
    'hdSetSchedulerRate': (None, [ctypes.c_ulong]),
    'hdScheduleAsynchronous': (HDSchedulerHandle, [HDCallback, ctypes.c_void_p, ctypes.c_ushort]),
    'hdUnschedule': (None, [HDSchedulerHandle]),
}


class HDLibraryError(OSError):
    """libHD.so cannot be loaded or is not the API expected."""


class HDError(RuntimeError):
    """An error reported by hdGetError: code, internal code and the library's text."""

    def __init__(self, code, internal, text, during=''):
        self.code, self.internal, self.text = code, internal, text
        super().__init__(f'HD error 0x{code:04x} ({text}, internal {internal})'
                         + (f' during {during}' if during else ''))


_loaded = {}


def load(path=None):
    """The HD library (loaded once per path); HDLibraryError if missing or incompatible."""
    candidates = [path] if path else ([os.environ[ENV]] if os.environ.get(ENV) else [])
    if not candidates:
        candidates = [ctypes.util.find_library('HD') or 'libHD.so']
    name = candidates[0]
    if name in _loaded:
        return _loaded[name]
    try:
        lib = ctypes.CDLL(name)
    except OSError as exc:
        raise HDLibraryError(
            f'OpenHaptics HD library not loaded: {name!r} ({exc}); install OpenHaptics (libHD.so '
            f'in /usr/lib) or give its path with the hd_library parameter or {ENV}') from exc
    missing = [f for f in SIGNATURES if not hasattr(lib, f)]
    if missing:
        raise HDLibraryError(f'{name} is not the OpenHaptics HD API: it lacks {missing}')
    for fname, (restype, argtypes) in SIGNATURES.items():
        fn = getattr(lib, fname)
        fn.restype, fn.argtypes = restype, argtypes
    _loaded[name] = lib
    return lib


def check(lib, during=''):
    """Raise HDError if the library has an error pending (hdGetError clears it)."""
    err = lib.hdGetError()
    if err.errorCode != HD_SUCCESS:
        text = lib.hdGetErrorString(err.errorCode)
        raise HDError(err.errorCode, err.internalErrorCode,
                      text.decode(errors='replace') if text else 'no text', during)

# The C declarations of delta_hil/bus/emulated/wire.py's classes (Cython's augmenting .pxd of a pure Python mode module):
# the bus process's server (delta_hil/bus/emulated/server.py) cimports them, so it reads a frame or an event and calls the wire
# as C, not through Python attribute lookups. Interpreted, the same classes keep these attributes as plain ones.

cdef class WireFrame:
    cdef readonly str node
    cdef readonly unsigned long long can_id
    cdef readonly bint extended
    cdef readonly bint remote
    cdef readonly int dlc
    cdef readonly bytes data
    cdef public double ready  # when it reached the node's queue [s]
    cdef readonly int attempts
    cdef readonly int bits  # on the wire when sent without error
    cdef readonly double won  # when its last attempt started [s]
    cdef unsigned long long key  # arbitration_key as one integer
    cdef NodeState owner  # the node whose queue it is in

    cdef void _set(self, str node, long long can_id, bint extended, bint remote, int dlc, bytes data, double ready)


cdef class WireEvent:
    cdef readonly str kind
    cdef readonly double t
    cdef readonly object frame  # a WireFrame or None
    cdef readonly tuple to
    cdef readonly int error_id
    cdef readonly bytes error_data
    cdef readonly bint bus_error
    cdef readonly object info  # a state event's dict (state, tec, rec), else None
    # a timeline event: when the attempt ends [s], its bits on the wire, its outcome, which attempt of the frame it
    # is, how many frames contended, whether it went out on a disconnected node's own stub of wire
    cdef readonly double end
    cdef readonly int bits
    cdef readonly str outcome
    cdef readonly int attempt
    cdef readonly int contenders
    cdef readonly bint stub


cdef class NodeState:
    cdef readonly str name
    cdef readonly bint listen_only
    cdef public bint connected
    cdef readonly object queue  # deque of WireFrame
    cdef WireFrame head  # queue[0], or None when the queue is empty
    cdef tuple only  # (name,): the receivers of an event for this node alone
    cdef bint attached  # False once it left the wire
    cdef bint load  # a background sender of the wire's own, not a client
    cdef readonly int tec
    cdef readonly int rec
    cdef readonly double bus_off_at
    cdef double stub_idle  # a disconnected node's own wire stub is idle from here on
    cdef int flags  # the controller-status bits last reported
    cdef int code  # ACTIVE, PASSIVE or BUS_OFF
    cdef long long n_tx, n_rx, n_tx_errors, n_rx_errors, n_ack_errors, n_arbitration_lost, n_bus_off, n_refused
    cdef long long n_rx_overflow

    cdef bint hears(self)


cdef class BitErrors:
    cdef public double p
    cdef public int burst
    cdef public frozenset ids
    cdef public frozenset nodes
    cdef public double at
    cdef public double until
    cdef public bint enabled  # switched by a caller whose clock is not the wire's

    cpdef bint hits(self, WireFrame frame, double t, object rng)


cdef class Load:
    cdef readonly str node
    cdef readonly int can_id
    cdef readonly int dlc
    cdef readonly double period
    cdef readonly double next
    cdef public double until


cdef class Wire:
    cdef readonly double bit_time
    cdef readonly int tx_queue
    cdef readonly double restart_s
    cdef readonly dict nodes
    cdef readonly dict left  # nodes that detached
    cdef readonly double idle_at  # idle from here on (after the interframe space)
    cdef readonly list bit_errors
    cdef readonly list stuck  # stuck-dominant intervals (start, end) [s]
    cdef readonly list loads  # background senders
    cdef readonly object rng
    cdef readonly double busy_s  # every attempt's wire time, error flags included
    cdef readonly long long frames_ok
    cdef public bint timeline
    cdef list order  # the nodes in the order they attached
    cdef WireFrame cur  # the frame on the wire, or None
    cdef double cur_start
    cdef double cur_end
    cdef int cur_outcome

    cpdef bint submit(self, WireFrame frame)
    cdef double _stuck_until(self, double t)
    cdef double _arbitration_at(self)
    cdef double _next(self)  # next_event() as C for the bus's server: INF when nothing is pending
    cpdef list advance(self, double t)
    cpdef list finish_current(self)
    cpdef bint busy(self)
    cpdef list run(self, int limit)
    cdef void _step(self, double now, list events)
    cdef void _alone(self, NodeState n, double start, list events)
    cdef void _ack_error(self, NodeState tx, WireFrame frame, double t, list events)
    cdef void _arbitrate(self, double start, list events)
    cdef bint _bit_error(self, WireFrame frame, double t)
    cdef bint _acknowledged(self, NodeState tx)
    cdef void _finish(self, list events)
    cdef void _status(self, NodeState n, double t, list events, int extra)


cpdef unsigned int crc15(unsigned long long can_id, bint extended=*, bint remote=*, int dlc=*, bytes data=*)
cpdef int frame_bits(unsigned long long can_id, bint extended=*, bint remote=*, int dlc=*, bytes data=*)
cpdef WireFrame new_frame(str node, long long can_id, bint extended, bint remote, int dlc, bytes data, double ready)
cpdef str frame_error(object can_id, bint extended, bint remote, long long dlc, Py_ssize_t data_len)

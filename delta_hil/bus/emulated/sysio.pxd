# C declarations of the system calls the bus process's server makes compiled (delta_hil/bus/emulated/server.py cimports them
# under `if cython.compiled:`): it waits, reads and writes its sockets with epoll_wait(2), ppoll(2), recv(2), send(2)
# and ioctl(2) on their file descriptors, into buffers of its own, and reads the wall clock with clock_gettime(2).
# Interpreted, server.py takes the socket, select, fcntl and time modules' way instead; nothing here is seen by Python.

cdef extern from "<errno.h>" nogil:
    int EWOULDBLOCK

cdef extern from "<sys/socket.h>" nogil:
    ssize_t c_recv "recv" (int fd, void *buf, size_t n, int flags)
    ssize_t c_send "send" (int fd, const void *buf, size_t n, int flags)
    int C_MSG_DONTWAIT "MSG_DONTWAIT"
    int C_MSG_NOSIGNAL "MSG_NOSIGNAL"

cdef extern from "<sys/ioctl.h>" nogil:
    int c_ioctl "ioctl" (int fd, unsigned long request, int *arg)
    unsigned long C_FIONREAD "FIONREAD"

cdef extern from "<sys/epoll.h>" nogil:
    ctypedef union epoll_data_t:
        int fd
    cdef struct epoll_event:
        unsigned int events
        epoll_data_t data
    int c_epoll_wait "epoll_wait" (int epfd, epoll_event *events, int maxevents, int timeout)

cdef extern from "<time.h>" nogil:
    cdef struct timespec:
        long tv_sec
        long tv_nsec
    int c_clock_gettime "clock_gettime" (int clk, timespec *tp)
    int C_CLOCK_REALTIME "CLOCK_REALTIME"

cdef extern from "<poll.h>" nogil:
    cdef struct pollfd:
        int fd
        short events
        short revents
    int c_ppoll "ppoll" (pollfd *fds, unsigned long nfds, const timespec *tmo, const void *sigmask)
    short C_POLLIN "POLLIN"

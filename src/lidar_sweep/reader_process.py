"""A generator run in a child process of its own, its items handed to this process through a pipe.

Why: reading and decoding a bag is Python-bound (one unpack per record), so a reader thread holds the GIL and
gains nothing; a forked process reads and decodes the next chunks on the second core while this one projects
and writes (bag_to_cloud --jobs 2, issue 12). What the items are does not matter here: anything that pickles.
"""
import fcntl
import os
import signal

# Linux's fcntl to size a pipe, and a size that holds a whole decoded chunk (about 0.7 MB for a bag of rosbag
# record's 768 KB chunks): the child hands a chunk over and goes on reading instead of waiting until this
# process takes it (1 MB is the unprivileged limit, /proc/sys/fs/pipe-max-size).
F_SETPIPE_SZ = 1031
PIPE_BYTES = 1 << 20


class ReaderProcessError(RuntimeError):
    """The child process ended without handing over all its items (killed, or out of memory)."""


def _child(connection, generate, finish):
    # Ctrl-C reaches the whole process group: the parent handles it and ends this process; SIGTERM (the
    # parent's terminate()) ends it at once, not through the parent's own handler that fork copied.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    status = 0
    try:
        for item in generate():
            connection.send(("item", item))
        connection.send(("end", finish() if finish is not None else None))
    except BaseException as error:     # handed to the parent, which raises it where it reads
        status = 1
        try:
            connection.send(("error", error))
        except Exception:              # the error itself does not pickle: its text does
            try:
                connection.send(("error", ReaderProcessError("%s: %s" % (type(error).__name__, error))))
            except Exception:          # the parent has gone: nobody to tell
                pass
    finally:
        connection.close()
        # Out at once: no flush of the output buffers fork copied (the parent's to write, and a lock another
        # thread of the parent held at the fork would never be released here), no exit handlers.
        os._exit(status)


def iterate(generate, finish=None):
    """Yield the items of the generator ``generate()`` run in a forked child process; then return (as the
    generator's return value, for ``yield from``) what ``finish()`` gives in the child after the last item:
    the state the child's reading changed, which this process's copy does not see. An exception in the child
    is raised here; closing this generator early ends the child. Where no child process can be started, the
    generator runs in this process instead."""
    # Imported here: a short job, read in its own process, does not pay for multiprocessing's import.
    import multiprocessing
    context = multiprocessing.get_context("fork")
    receiver, sender = context.Pipe(duplex=False)
    try:
        fcntl.fcntl(sender.fileno(), F_SETPIPE_SZ, PIPE_BYTES)
    except OSError:                    # a smaller pipe only makes the handover wait more
        pass
    child = context.Process(target=_child, args=(sender, generate, finish), daemon=True)
    try:
        child.start()
    except OSError:
        # No process to be had (a process limit, no memory, or a broken stdout that multiprocessing flushes
        # before the fork): the same work, here.
        receiver.close()
        sender.close()
        yield from generate()
        return finish() if finish is not None else None
    sender.close()
    try:
        while True:
            try:
                kind, value = receiver.recv()
            except EOFError:
                child.join()
                raise ReaderProcessError("the reader process ended before the end of the recording (exit "
                                         "status %s)" % child.exitcode) from None
            if kind == "item":
                yield value
            elif kind == "error":
                raise value
            else:
                return value
    finally:
        receiver.close()
        if child.is_alive():
            child.terminate()
        child.join()

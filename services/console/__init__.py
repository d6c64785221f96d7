"""The operator's console: a live view of the deployment in a browser, and the readmit command.

::

    state     what the page shows, as a pure model fed with bodies, records and audit rows (no I/O)
    files     the local files it reads: JSON-lines tails and the audit log, read-only
    server    the loopback HTTP server: token, address and Host checks, the page, frames, the push stream
    replay    the same page over a recorded run (``mtd report RUN_DIR --serve``), with a time slider
    static/   the page itself: index.html, console.js, console.css (no build step, no network)
    __main__  the live service: Zenoh in the main thread, console.key, the sealed admin command
"""

"""po4ao as a real-time-controller (RTC) client: shared-memory streams and the bench plant.

=====================  ==============================================================
module                 holds
=====================  ==============================================================
``rtc.isio``           pure-Python ImageStreamIO v2.00 streams (milk, cacao, COSMIC)
``rtc.dao``            pure-Python DAO streams (Durham-Adaptive-Optics/daoBase)
``rtc._dao_sem``       DAO's named semaphores: names, opening, creation, removal
``rtc._mapped``        what the two ports share: the mapped file, the read/write protocol
``rtc._posix``         libc through ctypes: unnamed and named POSIX semaphores
``rtc.stream``         the stream interface (``Stream``, ``open_stream``), :class:`FrameReader`
``rtc.errors``         the stream errors and the layout check (re-exported by ``rtc.stream``)
``rtc.bench``          the bench file (TOML): port, streams, mask, modes, units, sign
``rtc.plant``          :class:`RTCPlant`, the pipeline contract over two streams
``rtc.emulator``       the embedded simulator behind streams (``po4ao bench-emulator``), fault
                       injection, :class:`EmulatorProcess` (the emulator as a separate process)
=====================  ==============================================================

Nothing is imported until used (``from po4ao.rtc.plant import RTCPlant``).
"""

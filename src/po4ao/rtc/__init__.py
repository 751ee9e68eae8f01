"""po4ao as a real-time-controller (RTC) client: shared-memory streams and the bench plant.

=====================  ==============================================================
module                 holds
=====================  ==============================================================
``rtc.isio``           pure-Python ImageStreamIO v2.00 streams (milk, cacao, COSMIC)
``rtc.stream``         the stream interface, errors, :class:`FrameReader` (catch-up)
``rtc.bench``          the bench file (TOML): streams, mask, modes, units, sign
``rtc.plant``          :class:`RTCPlant`, the pipeline contract over two streams
``rtc.emulator``       the embedded simulator behind streams (``po4ao bench-emulator``)
=====================  ==============================================================

Nothing is imported until used (``from po4ao.rtc.plant import RTCPlant``).
"""

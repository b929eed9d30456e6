"""Every boundary of the system behind a small interface, each with a real backend and a
simulated one chosen by configuration (as gpiozero's pin factories, python-can's virtual bus):

    drive.py        Drive: one motor axis of the slave (real: AZD-KD over Modbus RTU)
    motion.py       MotionSource: the operator's hand on the master (real: encoders, GPIO, ADC)
    clock.py        Clock: real time, or simulated time running faster for tests
    link.py         the master–slave TCP/TLS link (asyncio streams around protocol/)
    plant/          the slave's physics for the simulated drives and the analysis
    logs.py         structlog set-up shared by both daemons and the tools
"""

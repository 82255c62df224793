# pyxcp configuration for the ETC ECU on the default bus: udp_multicast group 239.255.76.67,
# port 43113, hop_limit 0 (nothing leaves this host). Use: python xcp_session.py -c pyxcp_conf.py
from ecu.xcp.security import seed_n_key_function   # key from ETC_XCP_SECRET (same as the ECU's)

c = get_config()  # noqa: F821 (pyxcp/traitlets provide it)
c.Transport.layer = "CAN"
c.Transport.Can.interface = "udp_multicast"
c.Transport.Can.channel = "239.255.76.67"
c.Transport.Can.Udp_Multicast.port = 43113
c.Transport.Can.Udp_Multicast.hop_limit = 0
c.Transport.Can.can_id_master = 0x600              # [xcp] cmd_id
c.Transport.Can.can_id_slave = 0x601               # [xcp] res_id
c.Transport.Can.daq_identifier = [0x602]           # DAQ list 0 in PID_OFF mode: [xcp] daq_id
c.Transport.Can.pid_off = True
c.General.seed_n_key_function = seed_n_key_function

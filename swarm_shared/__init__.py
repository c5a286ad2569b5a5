"""What the companion (`cap_companion`) and the simulator (`sim_vehicle`) both use and
neither owns: geodesy (`geo`) and the MCAP log writer (`mcap_log`). It imports neither
package, so both may import it; MAVLink's vocabulary shared the same way is `mavlink_vocab`."""

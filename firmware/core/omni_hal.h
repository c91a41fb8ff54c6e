/* The only interface between the portable controller core and a chip (or a host test).
 *
 * Each target provides these functions (firmware/avr/hal_avr.c on the ATmega2560,
 * firmware/host/hal_host.c for the host unit tests). The core never touches a register.
 * Units: duty in int16 counts (+-32767 = +-100 %), time in microseconds since boot
 * (wrapping at 2^32), encoder counts since boot (wrapping int32).
 */
#ifndef OMNI_HAL_H
#define OMNI_HAL_H

#include <stdint.h>

/* Queue bytes for the host. Returns 1 if all n were queued, 0 if there was no room for all
 * of them (then none are queued). Never blocks. */
uint8_t hal_uart_write(const uint8_t *data, uint8_t n);

/* Free room in the transmit queue, in bytes. */
uint16_t hal_uart_tx_room(void);

/* Microseconds since boot, wrapping at 2^32. */
uint32_t hal_micros(void);

/* Drive motors 0..n-1 with duty[i] in -32767..32767: PWM magnitude + direction pin, all
 * motors in one critical section (no mix of old and new duties between motors). 0 must stop
 * the output (brake or coast, as the driver board does). */
void hal_apply_duty(const int16_t *duty, uint8_t n);

/* Encoder counts of motor i since boot (wrapping int32). */
int32_t hal_encoder(uint8_t motor);

/* Fault bits (OMNI_FAULT_OVERCURRENT / OMNI_FAULT_UNDERVOLTAGE) the board's inputs report
 * now; 0 on a board without such inputs. */
uint16_t hal_fault_inputs(void);

#endif

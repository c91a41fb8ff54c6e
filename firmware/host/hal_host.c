/* Host HAL for the unit tests: records what the core drives. */
#include "hal_host.h"

uint8_t host_tx[HOST_TX_CAP];
uint16_t host_tx_len;
uint16_t host_tx_cap = HOST_TX_CAP;
int16_t host_duty[OMNI_MAX_MOTORS];
int32_t host_enc[OMNI_MAX_MOTORS];
uint16_t host_fault_bits;
uint32_t host_now_us;

uint8_t hal_uart_write(const uint8_t *data, uint8_t n) {
    if ((uint16_t)(host_tx_cap - host_tx_len) < n)
        return 0;
    for (uint8_t i = 0; i < n; i++)
        host_tx[host_tx_len++] = data[i];
    return 1;
}

uint16_t hal_uart_tx_room(void) { return (uint16_t)(host_tx_cap - host_tx_len); }
uint32_t hal_micros(void) { return host_now_us; }
void hal_apply_duty(const int16_t *duty, uint8_t n) {
    for (uint8_t i = 0; i < n; i++)
        host_duty[i] = duty[i];
}
int32_t hal_encoder(uint8_t motor) { return host_enc[motor]; }
uint16_t hal_fault_inputs(void) { return host_fault_bits; }

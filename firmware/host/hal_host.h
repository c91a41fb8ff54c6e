#ifndef HAL_HOST_H
#define HAL_HOST_H
#include "../core/omni_hal.h"
#include "../core/omni_proto.h"

#define HOST_TX_CAP 4096u
extern uint8_t host_tx[HOST_TX_CAP];
extern uint16_t host_tx_len, host_tx_cap;
extern int16_t host_duty[OMNI_MAX_MOTORS];
extern int32_t host_enc[OMNI_MAX_MOTORS];
extern uint16_t host_fault_bits;
extern uint32_t host_now_us;
#endif

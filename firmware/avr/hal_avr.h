#ifndef OMNI_HAL_AVR_H
#define OMNI_HAL_AVR_H
#include <stdint.h>

/* Set up UART0, the PWM timers, the direction pins, encoders, fault inputs and the clock. */
void hal_init(void);

/* Next received byte into *b; returns 0 if none is waiting. */
uint8_t hal_uart_read(uint8_t *b);

/* Returns 1 (and clears it) if a 1 ms tick passed since the last call. */
uint8_t hal_tick_taken(void);
/* Interrupts off: a received byte is waiting / a tick is waiting. */
uint8_t hal_uart_rx_pending(void);
uint8_t hal_tick_pending(void);
#endif
